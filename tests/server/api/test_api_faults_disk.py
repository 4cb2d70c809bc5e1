"""The data folder's disk full under a running server, for real: the data folder (and the
SQLite store in it, as a default install keeps it) on a 4 MB tmpfs mounted for the test. An
upload larger than the space left is refused 507 with nothing of it kept (no partial file, no
row); with the disk then filled to the last byte the e-stop latches on every try, a reading and
a twin job are answered cleanly; once space is freed the same upload is stored and the robot
resets and moves."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from api_support import Api, Heartbeat, open_api, upload
from fault_support import (
    cache_tokens,
    estop_holds,
    moves_again,
    reset_robot,
    start_drive,
    state,
    unfinished_jobs,
    wait_for,
)
from sqlmodel import Session, func, select

from pipeline.cloud import PointCloud, write_cloud
from server.store.models import Cloud, Job, Reading

pytestmark = pytest.mark.slow

DISK_MB = 4


@contextmanager
def small_tmpfs(where: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` mounted at ``where``, unmounted afterwards whatever happens (lazily
    if something still holds it open)."""
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root (the full-disk fault is not simulated)")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m,mode=0755", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"this machine does not allow mounting a tmpfs: {done.stderr.strip()}")
    try:
        yield where
    finally:
        if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(where)], check=True)


def fill(path: Path, leave_bytes: int = 0) -> int:
    """Write ``path`` until its disk has ``leave_bytes`` free (or fewer); the bytes written."""
    free = shutil.disk_usage(path.parent).free - leave_bytes
    written = 0
    with path.open("ab") as f:
        chunk = b"\0" * 65536
        while written < free:
            try:
                written += f.write(chunk[: min(len(chunk), free - written)])
                f.flush()
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
    return written


def _files(data: Path) -> set[str]:
    """The data folder's files, but for the store's own and the test's fillers."""
    return {
        p.relative_to(data).as_posix()
        for p in data.rglob("*")
        if p.is_file() and not p.name.startswith(("stalkbot.db", "filler"))
    }


def _count(api: Api, table: object) -> int:
    with Session(api.app.state.engine) as session:
        return int(session.exec(select(func.count()).select_from(table)).one())  # type: ignore[call-overload]


def _big_cloud(path: Path, megabytes: float) -> Path:
    rng = np.random.default_rng(7)
    n = int(megabytes * 1e6 / 27)  # binary PLY: three doubles and three bytes a point
    xyz = rng.uniform(-1.0, 1.0, (n, 3))
    return write_cloud(PointCloud(xyz, rng.integers(0, 255, (n, 3), np.uint8)), path)


def test_fault_data_folder_full_during_an_upload(tmp_path: Path) -> None:
    cloud = _big_cloud(tmp_path / "big.ply", 3.0)
    with small_tmpfs(tmp_path / "data", DISK_MB) as data, open_api(data) as api:
        cache_tokens(api)
        reset_robot(api)
        plot = api.ok("POST", "/api/plots", json={"row": "full", "plot": "1"})
        before = _files(data)
        counts = {t: _count(api, t) for t in (Cloud, Job, Reading)}
        leave = cloud.stat().st_size // 3  # a third of it fits
        fill(data / "filler-1", leave_bytes=leave)
        assert shutil.disk_usage(data).free < cloud.stat().st_size

        r = upload(api, cloud)
        assert r.status_code == 507, (r.status_code, r.text)
        assert "the data folder is full" in r.json()["detail"], r.text
        assert _files(data) == before  # no partial file in clouds/ (nor its temporary)
        assert _count(api, Cloud) == counts[Cloud]

        # the disk full to the last byte during a drive: the robot's safety path needs none
        with Heartbeat(api):
            start_drive(api)
            fill(data / "filler-2")
            estop_holds(api)
        for path, body in (
            ("/api/readings", {"plot_id": plot["id"], "force_n": 50.0}),
            ("/api/datasets/twin", {"profile": "s7", "frames": 1, "scale": 0.1}),
        ):
            r = api.client.post(path, json=body, headers=api.auth())
            assert r.status_code == 507, (path, r.status_code, r.text)
            assert "disk is full" in r.json()["detail"] and "\n" not in r.json()["detail"]
        assert api.ok("GET", "/api/robot/events", "viewer")["total"] > 0  # reads go on
        s = state(api)
        assert s["log_backlog"] > 0 and "full" in s["log_error"], s
        estop_holds(api)

        for filler in data.glob("filler-*"):
            filler.unlink()
        wait_for(lambda: state(api)["log_backlog"] == 0, 30, "the event log drained")
        assert state(api)["log_error"] is None
        # nothing of the refused reading and twin job was kept: only the drive's job is new
        assert _count(api, Reading) == counts[Reading] and _count(api, Job) == counts[Job] + 1
        assert _files(data) == before
        r = upload(api, cloud)
        assert r.status_code == 201, r.text
        assert _count(api, Cloud) == counts[Cloud] + 1
        moves_again(api)


def test_fault_data_folder_full_the_drives_job_row_ends(tmp_path: Path) -> None:
    with small_tmpfs(tmp_path / "data", DISK_MB) as data, open_api(data) as api:
        cache_tokens(api)
        reset_robot(api)
        with Heartbeat(api):
            drive = start_drive(api)
            fill(data / "filler")
            estop_holds(api, tries=1)
            time.sleep(1.0)  # the drive has stopped; its job's end is refused
        (data / "filler").unlink()
        wait_for(lambda: state(api)["log_backlog"] == 0, 30, "the event log drained")
        deadline = time.monotonic() + 15
        while unfinished_jobs(api.app.state.engine) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert unfinished_jobs(api.app.state.engine) == []
        job = api.ok("GET", f"/api/jobs/{drive}", "viewer")
        assert job["status"] == "failed" and "estop" in job["error"], job
