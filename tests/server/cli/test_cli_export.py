"""``stalkbot export brapi`` end to end through the command, on a real store (``brapi_support``):
the folder of three BrAPI list responses, a push to a BrAPI server of the tests' own (the token
from the option or the environment), and a one-line error with exit code 1 and nothing written
for every kind of bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from brapi_support import fake_brapi, fill_store

from server.services.export.brapi import (
    ListResponse,
    Observation,
    ObservationUnit,
    ObservationVariable,
)

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
TOKEN = "brapi-secret"
MODELS = {
    "observationvariables": ObservationVariable,
    "observationunits": ObservationUnit,
    "observations": Observation,
}


def run(*args: object, **env: str) -> subprocess.CompletedProcess[str]:
    # the store is --data's alone, whatever the environment running the tests says
    clean = {k: v for k, v in os.environ.items() if "DATABASE_URL" not in k}
    clean = {k: v for k, v in clean.items() if not k.startswith("STALKBOT_")}
    return subprocess.run(
        [*STALKBOT, "export", "brapi", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**clean, **env},
    )


def assert_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    """Exit code 1 and the error as the last line of stderr (warnings may come before it)."""
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and needle in lines[-1], proc.stderr
    assert all(line.startswith(("warning: ", "error: ")) for line in lines), proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("data")
    fill_store(folder)
    return folder


COUNTS = "3 variables, 4 observation units (2 plots, 2 plants), 5 observations"


def test_export_to_a_folder(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "brapi"
    proc = run("--out", out, "--data", data, "--study", "s-1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"wrote {out}: {COUNTS}"
    warnings = proc.stderr.strip().splitlines()
    assert len(warnings) == 2 and all(w.startswith("warning: ") for w in warnings)
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{r}.json" for r in MODELS)
    for resource, model in MODELS.items():
        text = (out / f"{resource}.json").read_text()
        parsed = ListResponse[model].model_validate_json(text)  # type: ignore[valid-type]
        assert parsed.metadata.pagination is not None
        assert parsed.metadata.pagination.totalCount == len(parsed.result.data)
    observations = json.loads((out / "observations.json").read_text())["result"]["data"]
    assert {o["studyDbId"] for o in observations} == {"s-1"}
    assert [p.name for p in tmp_path.iterdir()] == ["brapi"]


def test_push_to_a_brapi_server(data: Path, tmp_path: Path) -> None:
    with fake_brapi(TOKEN) as server:
        proc = run("--data", data, "--push", server.url, "--token", TOKEN, "--batch-size", 2)
        assert proc.returncode == 0, proc.stderr
        assert server.problems == []
        pushed = "3 variables, 4 observation units, 5 observations in 7 requests"
        assert f"pushed to {server.url}: {pushed}" in proc.stdout
        assert len(server.stored["observations"]) == 5
        # the token from the environment; a folder and a push at once
        out = tmp_path / "both"
        proc = run("--out", out, "--data", data, "--push", server.url, STALKBOT_BRAPI_TOKEN=TOKEN)
        assert proc.returncode == 0, proc.stderr
        assert f"wrote {out}" in proc.stdout and "in 4 requests" in proc.stdout
        assert server.problems == [] and len(server.stored["observations"]) == 10


def test_a_refused_push_is_one_line_and_the_folder_stays_whole(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "brapi"
    with fake_brapi(TOKEN) as server:
        proc = run("--out", out, "--data", data, "--push", server.url, "--token", "wrong")
    assert_error(proc, f"POST {server.url}/variables answered 401")
    assert "Missing or expired authorization token" in proc.stderr
    assert len(list(out.iterdir())) == 3  # written before the push, complete


def test_bad_input(data: Path, tmp_path: Path) -> None:
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    url = "http://127.0.0.1:9/brapi/v2"
    out = tmp_path / "out"
    cases = [
        ((), "give --out DIR"),
        (("--out", out, "--push", url), "--push and --token go together"),
        (("--out", out, "--token", TOKEN), "--push and --token go together"),
        (("--push", "ftp://h", "--token", TOKEN), "not an http(s) URL"),
        (("--push", url, "--token", TOKEN, "--batch-size", 0), "--batch-size"),
        (("--out", full), "not an empty folder"),
        (("--out", tmp_path / "no" / "such" / "out"), "does not exist"),
        (("--out", out, "--data", tmp_path / "nothing"), "no stalkbot store at"),
    ]
    for args, needle in cases:
        proc = run(*args) if "--data" in args else run(*args, "--data", data)
        assert_error(proc, needle)
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]
