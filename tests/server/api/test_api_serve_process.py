"""``stalkbot serve`` as a process: it answers /api/health soon after it starts, and a server
killed with SIGKILL in the middle of a job leaves no processes behind and restarts with a
consistent store and that job marked failed."""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from pathlib import Path

import httpx
import pytest

from server.bench.server import TARGETS
from server.bench.serving import serve

HEALTH_BOUND_S = 10.0
"""Generous for a loaded test machine; the target (3 s) is the benchmark's."""


def process_group(pgid: int) -> list[tuple[int, str]]:
    """The live (not zombie) processes of process group ``pgid``: (pid, command line)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            state, _, group = (proc / "stat").read_text().rsplit(")", 1)[1].split()[:3]
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(group) == pgid and state != "Z":
            found.append((int(proc.name), cmd[:120]))
    return found


def _wait_gone(pgid: int, timeout_s: float = 15.0) -> float:
    """Seconds until process group ``pgid`` has no live process; fails (and kills what is left)
    after ``timeout_s``."""
    t0 = time.monotonic()
    while left := process_group(pgid):
        if time.monotonic() - t0 > timeout_s:
            os.killpg(pgid, signal.SIGKILL)
            pytest.fail(f"still running {timeout_s} s after the server ended: {left}")
        time.sleep(0.1)
    return time.monotonic() - t0


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads /proc (Linux)")
def test_health_answers_soon_after_the_start(tmp_path: Path) -> None:
    with serve(tmp_path / "data") as served:
        target = TARGETS["health_s"]
        print(f"first /api/health 200 {served.startup_s:.2f} s after the start (target {target} s)")
        assert served.startup_s < HEALTH_BOUND_S
        assert served.token is not None
        me = httpx.get(f"{served.url}/api/me", headers=served.headers()).json()
        assert me == {"id": 1, "name": "operator", "role": "operator"}
        pgid = served.process.pid
    _wait_gone(pgid)  # a clean stop leaves nothing running either


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads /proc (Linux)")
def test_a_server_killed_mid_job_restarts_consistent(tmp_path: Path) -> None:
    data = tmp_path / "data"
    with serve(data, stop=False) as served:
        token = served.token
        assert token is not None
        h = served.headers()
        with httpx.Client(base_url=served.url, headers=h, timeout=30) as http:
            plot = http.post("/api/plots", json={"row": "R1", "plot": "P1"}).json()
            kept = http.post("/api/readings", json={"plot_id": plot["id"], "force_n": 70.0})
            assert kept.status_code == 201
            # a twin of a few seconds; killed while it renders
            body = {"profile": "flash", "seed": 2, "frames": 5, "scale": 0.5}
            job_id = http.post("/api/datasets/twin", json=body).json()["id"]
            deadline = time.monotonic() + 60
            while (job := http.get(f"/api/jobs/{job_id}").json())["status"] != "running":
                assert time.monotonic() < deadline, job
                time.sleep(0.05)
            time.sleep(0.5)
        pgid = served.process.pid
        workers = [p for p in process_group(pgid) if p[0] != pgid]
        assert workers, "the job runs in worker processes"
        served.kill()
    gone_s = _wait_gone(pgid)
    print(f"the killed server's {len(workers)} worker processes exited within {gone_s:.1f} s")

    # the store is whole, and the job that was running is failed, not running
    with sqlite3.connect(data / "stalkbot.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    with serve(data) as again:
        assert again.token is None  # it has users: no new operator
        with httpx.Client(base_url=again.url, headers=h, timeout=30) as http:
            job = http.get(f"/api/jobs/{job_id}").json()
            assert job["status"] == "failed" and "server stopped" in job["error"], job
            assert job["finished_at"] is not None
            assert http.get("/api/datasets").json()["total"] == 0  # nothing half-recorded
            readings = http.get("/api/readings", params={"plot_id": plot["id"]}).json()
            assert [r["id"] for r in readings["items"]] == [kept.json()["id"]]
            running = http.get("/api/jobs", params={"status": "running"}).json()
            assert running["total"] == 0
            # and it works: a small twin to the end
            body = {"profile": "duo3d", "seed": 0, "frames": 1, "scale": 0.3}
            new_id = http.post("/api/datasets/twin", json=body).json()["id"]
            deadline = time.monotonic() + 120
            while (job := http.get(f"/api/jobs/{new_id}").json())["status"] in (
                "queued",
                "running",
            ):
                assert time.monotonic() < deadline, job
                time.sleep(0.05)
            assert job["status"] == "done", job
        pgid = again.process.pid
    _wait_gone(pgid)
