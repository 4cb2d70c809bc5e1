"""The ``shared_data`` fixture of tests/conftest.py, run in a pytest of its own: absent data
fails a test that needs it (saying where it looked and what to do), ``--skip-missing-data``
turns that into a skip, and present data is handed over. The suite's own command
(scripts/test.sh, the pytest options in pyproject.toml) does not pass the option."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
NEEDS_DATA = """
def test_reads_data(shared_data):
    assert str(shared_data) == {expected!r}
"""


def _repo_copy(pytester: pytest.Pytester) -> Path:
    """A repository of one test that needs the data, with this suite's conftest.py, in
    ``pytester.path/repo``; its data folder would be ``pytester.path/shared/data``."""
    tests = pytester.path / "repo" / "tests"
    tests.mkdir(parents=True)
    shutil.copy(HERE / "conftest.py", tests / "conftest.py")
    data = (pytester.path / "shared" / "data").resolve()
    (tests / "test_needs_data.py").write_text(NEEDS_DATA.format(expected=str(data)))
    return data


def _run(pytester: pytest.Pytester, *args: str) -> pytest.RunResult:
    return pytester.runpytest("repo/tests", "-p", "no:cacheprovider", "-p", "no:dash", *args)


def test_missing_data_fails_with_where_and_what_to_do(pytester: pytest.Pytester) -> None:
    data = _repo_copy(pytester)
    result = _run(pytester)
    result.assert_outcomes(errors=1)
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines(
        [f"*real data not found at {data}: put the shared data folder there, or run with "
         "--skip-missing-data to skip the tests that need it*"]
    )  # fmt: skip


def test_missing_data_skips_only_when_asked(pytester: pytest.Pytester) -> None:
    data = _repo_copy(pytester)
    result = _run(pytester, "--skip-missing-data", "-rs")
    result.assert_outcomes(skipped=1)
    assert result.ret == pytest.ExitCode.OK
    result.stdout.fnmatch_lines([f"*real data not found at {data} (--skip-missing-data)*"])


def test_present_data_is_handed_over(pytester: pytest.Pytester) -> None:
    data = _repo_copy(pytester)
    data.mkdir(parents=True)
    _run(pytester).assert_outcomes(passed=1)
    _run(pytester, "--skip-missing-data").assert_outcomes(passed=1)


def test_the_suite_command_does_not_skip_missing_data() -> None:
    script = (REPO / "scripts" / "test.sh").read_text()
    assert "pytest" in script and "--skip-missing-data" not in script
    options = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]
    assert "--skip-missing-data" not in options["ini_options"]["addopts"]
