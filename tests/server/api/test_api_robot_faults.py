"""Either side of the robot's link failing, for real: the controller process killed during a
measure (the API reports it at once, refuses motion, stores no reading, and starts a new
controller only on an operator's reset), and the server process killed during a drive (a
controller run apart stops the drive at once and keeps serving; a child controller stops and
ends with its server)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from api_support import Heartbeat, open_api

from hardware.controller.client import ControllerClient
from server.bench.serving import REPO, free_port, serve, stalkbot_command

pytestmark = pytest.mark.slow


def _wait(predicate: object, timeout_s: float, what: str) -> float:
    """Poll until ``predicate()``; how long it took."""
    t0 = time.monotonic()
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() - t0 < timeout_s, f"{what} within {timeout_s} s"
        time.sleep(0.01)
    return time.monotonic() - t0


def test_fault_controller_sigkill_during_a_measure(tmp_path: Path) -> None:
    with open_api(tmp_path) as api:
        state = api.ok("GET", "/api/robot/state", "viewer")
        pid = state["controller"]["pid"]
        with Heartbeat(api):
            job_id = api.ok("POST", "/api/robot/measure", json={"target": [0.0, 0.42, 0.6]})["id"]
            _wait(lambda: api.ok("GET", "/api/robot/state", "viewer")["busy"], 5, "busy")
            time.sleep(0.5)  # on the way to the stalk
            os.kill(pid, signal.SIGKILL)
            seen = _wait(
                lambda: api.ok("GET", "/api/robot/state", "viewer")["state"] == "fault", 2, "fault"
            )
        assert seen < 1.0
        state = api.ok("GET", "/api/robot/state", "viewer")
        assert state["fault"] == "controller_lost" and not state["controller"]["alive"], state
        assert "signal 9" in state["fault_detail"] and "reset" in state["fault_detail"]
        job = api.wait(job_id, timeout_s=10)
        assert job["status"] == "failed" and "signal 9" in job["error"], job
        readings = api.ok("GET", "/api/readings", "viewer")["items"]
        assert [r for r in readings if r.get("job_id") == job_id] == []

        r = api.client.post("/api/robot/move", json={"x": 0.5}, headers=api.auth())
        assert r.status_code == 409 and "not running" in r.json()["detail"], r.text
        ack = api.ok("POST", "/api/robot/estop", "viewer")
        assert ack["latched"] is False and ack["ok"] is True
        r = api.client.post("/api/robot/reset", headers=api.auth("labeller"))
        assert r.status_code == 403  # only an operator starts a new controller
        api.ok("POST", "/api/robot/reset")
        state = api.ok("GET", "/api/robot/state", "viewer")
        assert state["state"] == "inactive" and state["controller"]["alive"], state
        assert state["controller"]["pid"] != pid
        with Heartbeat(api):
            jog = api.ok("POST", "/api/robot/jog", json={"joint": 0, "delta": 0.02})["id"]
            assert api.wait(jog, timeout_s=20)["status"] == "done"
        names = [e["name"] for e in api.ok("GET", "/api/robot/events", "viewer")["items"]]
        assert "controller_lost" in names


def _robot_run(port: int, token: str) -> subprocess.Popen[str]:
    env = {**os.environ, "STALKBOT_ROBOT_TOKEN": token}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.Popen(
        stalkbot_command("robot", "run", "--port", str(port)),
        env=env,
        cwd=REPO,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def _connect(port: int, token: str) -> ControllerClient:
    deadline = time.monotonic() + 30
    while True:
        client = ControllerClient("127.0.0.1", port, token, name="watcher")
        try:
            client.connect()
            return client
        except Exception:
            assert time.monotonic() < deadline, "the controller did not start"
            time.sleep(0.2)


def test_fault_server_sigkill_during_a_drive_stops_a_controller_run_apart(
    tmp_path: Path,
) -> None:
    port, token = free_port(), "apart-token"
    controller = _robot_run(port, token)
    try:
        watcher = _connect(port, token)
        env = {"STALKBOT_ROBOT_URL": f"tcp://127.0.0.1:{port}", "STALKBOT_ROBOT_TOKEN": token}
        with (
            serve(tmp_path / "data", env=env) as served,
            httpx.Client(base_url=served.url, headers=served.headers(), timeout=10) as http,
        ):
            state = http.get("/api/robot/state").json()
            assert state["controller"]["external"] and state["controller"]["pid"] is None
            http.post("/api/robot/heartbeat")
            assert http.post("/api/robot/move", json={"x": 3.0}).status_code == 202
            _wait(lambda: watcher.state.get("busy"), 5, "the drive")
            http.post("/api/robot/heartbeat")
            time.sleep(0.2)
            served.kill()
            stopped = _wait(lambda: watcher.state.get("busy") is None, 1.0, "stopped")
        assert stopped < 0.5  # within the heartbeat timeout; the link closing stops it at once
        assert watcher.state["state"] == "fault", watcher.state
        assert watcher.state["fault"] in ("link_lost", "heartbeat_timeout")
        x = watcher.state["x_m"]
        time.sleep(0.3)
        assert watcher.state["x_m"] == x and controller.poll() is None  # at rest, still serving
        again = _connect(port, token)
        again.request("reset")
        assert again.state["state"] == "inactive"
        again.close()
        watcher.close()
    finally:
        controller.send_signal(signal.SIGTERM)
        controller.wait(timeout=10)


def test_fault_server_sigkill_ends_its_child_controller(tmp_path: Path) -> None:
    with serve(tmp_path / "data") as served:
        with httpx.Client(base_url=served.url, headers=served.headers(), timeout=10) as http:
            controller = http.get("/api/robot/state").json()["controller"]
        pid = controller["pid"]

        def gone() -> bool:
            try:
                status = Path(f"/proc/{pid}/status").read_text()
            except FileNotFoundError:
                return True
            return "State:\tZ" in status  # ended, waiting to be reaped

        assert controller["alive"] and not controller["external"] and not gone(), controller
        served.kill()
    assert _wait(gone, 5.0, "the child controller ended") < 5.0
    assert gone()


def test_a_robot_run_needs_a_token_off_loopback() -> None:
    out = subprocess.run(
        [*stalkbot_command("robot", "run", "--host", "0.0.0.0")],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "STALKBOT_ROBOT_TOKEN"},
        cwd=REPO,
        timeout=60,
    )
    assert out.returncode == 1 and "STALKBOT_ROBOT_TOKEN" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
