"""``stalkbot batch`` as a user runs it: a batch killed partway resumes and finishes without
redoing what was stored; a parameter file outside the model's bounds is refused before
anything runs; the command's help and the summary's shape."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from batch_support import FAST
from sqlalchemy import create_engine, text


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from server.cli import main; main()", *args]


def _runs(db: Path) -> int:
    if not db.is_file():
        return 0
    engine = create_engine(f"sqlite:///{db}")
    try:
        with engine.connect() as conn:
            return int(conn.execute(text("SELECT count(*) FROM run")).scalar_one())
    except Exception:  # the tables are not there yet
        return 0
    finally:
        engine.dispose()


@pytest.mark.slow
def test_a_killed_batch_resumes_without_redoing(twin_folders: list[Path], tmp_path: Path) -> None:
    data = tmp_path / "data"
    params = tmp_path / "fast.json"
    params.write_text(json.dumps(FAST))
    args = _cli("batch", *map(str, twin_folders), "--pipeline", "cylinder", "--params",
                str(params), "--workers", "1", "--data", str(data))  # fmt: skip
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while _runs(data / "stalkbot.db") < 2:
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.05)
    first.send_signal(signal.SIGKILL)
    first.communicate()
    stored = _runs(data / "stalkbot.db")
    assert 2 <= stored < len(twin_folders)

    again = subprocess.run(args, capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stderr
    summary = json.loads(again.stdout)
    assert summary["skipped"] == stored and summary["done"] == len(twin_folders) - stored
    assert summary["failed"] == 0 and "datasets," in again.stderr  # the progress bar
    assert _runs(data / "stalkbot.db") == len(twin_folders)  # nothing ran twice


def test_parameters_outside_the_bounds_are_refused_before_anything_runs(
    twin_folders: list[Path], tmp_path: Path
) -> None:
    params = tmp_path / "bad.json"
    params.write_text(json.dumps({"repeats": 0}))
    data = tmp_path / "data"
    args = _cli("batch", str(twin_folders[0]), "--pipeline", "cylinder", "--params",
                str(params), "--data", str(data))  # fmt: skip
    r = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "repeats" in r.stderr, r.stderr
    assert not data.exists()  # not even the store was opened
