"""Fixtures shared by the whole suite.

Real data is read from ``../shared/data`` (beside the repository) through the ``shared_data``
fixture only. Without that folder the tests that need it fail, with where it was looked for; a
developer running a part of the suite without the data says so with ``--skip-missing-data``,
and only then do they skip. (tests/test_shared_data.py runs this file in a pytest of its own.)
"""

from pathlib import Path

import pytest

pytest_plugins = ("pytester",)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
SKIP_MISSING_DATA = "--skip-missing-data"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        SKIP_MISSING_DATA,
        action="store_true",
        default=False,
        help=f"skip (do not fail) the tests that read real data when {SHARED_DATA} is absent",
    )


@pytest.fixture(scope="session")
def shared_data(request: pytest.FixtureRequest) -> Path:
    """The real data folder beside the repository (``../shared/data``). Absent, the test fails
    (or skips, with ``--skip-missing-data``)."""
    if SHARED_DATA.is_dir():
        return SHARED_DATA
    if request.config.getoption(SKIP_MISSING_DATA):
        pytest.skip(f"real data not found at {SHARED_DATA} ({SKIP_MISSING_DATA})")
    pytest.fail(
        f"real data not found at {SHARED_DATA}: put the shared data folder there, or run "
        f"with {SKIP_MISSING_DATA} to skip the tests that need it",
        pytrace=False,
    )
