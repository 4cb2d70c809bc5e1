"""The simulated robot behind the API: its state, the e-stop (a viewer's accepted), motions refused
while e-stopped (409), the reset (operators only), a drive along the row as a job, and a drive
stopped by an e-stop and by a silent operator (the heartbeat watchdog)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from api_support import Api

from pipeline.errors import StalkbotError


@pytest.fixture
def robot(api: Api) -> Iterator[Api]:
    """The shared app's robot, reset before and after the test."""
    api.ok("POST", "/api/robot/estop", "viewer")
    api.ok("POST", "/api/robot/reset")
    yield api
    api.ok("POST", "/api/robot/estop", "viewer")
    _wait_idle(api)
    api.ok("POST", "/api/robot/reset")


def _state(api: Api) -> dict[str, object]:
    return api.ok("GET", "/api/robot/state", "viewer")  # type: ignore[no-any-return]


def _wait_idle(api: Api, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _state(api)["busy"] is not None:
        assert time.monotonic() < deadline, "the robot stayed busy"
        time.sleep(0.02)


def test_state_estop_reset_and_refused_motions(robot: Api) -> None:
    api = robot
    state = _state(api)
    assert state["state"] in ("inactive", "active") and state["busy"] is None
    assert len(state["q"]) == 3 and len(state["qd"]) == 3  # type: ignore[arg-type]

    ack = api.ok("POST", "/api/robot/estop", "viewer")
    assert ack == {"ok": True, "state": "estopped"}
    assert _state(api)["state"] == "estopped"
    refused = [("/api/robot/move", {"x": 0.2}), ("/api/robot/measure", {"target": [0.4, 0, 0.5]})]
    for path, body in refused:
        r = api.client.post(path, json=body, headers=api.auth())
        assert r.status_code == 409 and "reset it first" in r.json()["detail"], r.text
    for role in ("viewer", "labeller"):
        r = api.client.post("/api/robot/reset", headers=api.auth(role))
        assert r.status_code == 403 and "operator" in r.json()["detail"]
    assert _state(api)["state"] == "estopped"
    ack = api.ok("POST", "/api/robot/reset")
    assert ack["state"] != "estopped" and _state(api)["state"] != "estopped"

    r = api.send_json("POST", "/api/robot/move", {"x": float("inf")})
    assert r.status_code == 422 and "x" in r.text


def test_a_drive_along_the_row(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 0.1})["id"]
    job = api.wait(job_id, timeout_s=20)
    assert job["status"] == "done" and job["kind"] == "move", job
    assert job["result"]["x_m"] == pytest.approx(x0 + 0.1)
    assert float(_state(api)["x_m"]) == pytest.approx(x0 + 0.1)  # type: ignore[arg-type]


def test_an_estop_stops_a_drive(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 2.0})["id"]
    deadline = time.monotonic() + 5
    while _state(api)["busy"] is None:
        assert time.monotonic() < deadline
        api.ok("POST", "/api/robot/heartbeat")
        time.sleep(0.02)
    r = api.client.post("/api/robot/move", json={"x": x0}, headers=api.auth())
    assert r.status_code == 409 and "busy" in r.json()["detail"]
    api.ok("POST", "/api/robot/heartbeat")
    time.sleep(0.2)
    api.ok("POST", "/api/robot/estop", "labeller")
    job = api.wait(job_id, timeout_s=10)
    assert job["status"] == "failed" and "the drive stopped at x" in job["error"], job
    state = _state(api)
    assert state["state"] == "estopped" and state["busy"] is None
    assert x0 < float(state["x_m"]) < x0 + 1.0  # type: ignore[arg-type]


def test_a_silent_operator_stops_a_drive(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    t0 = time.monotonic()
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 3.0})["id"]
    job = api.wait(job_id, timeout_s=10)
    assert job["status"] == "failed" and "heartbeat lost" in job["error"], job
    elapsed = time.monotonic() - t0
    state = _state(api)
    assert state["state"] == "estopped", state
    assert elapsed < 3.0 and float(state["x_m"]) < x0 + 1.0, (elapsed, state)  # type: ignore[arg-type]


def test_jog_a_joint_within_its_limits(robot: Api) -> None:
    api = robot
    q0 = _state(api)["q"]
    api.ok("POST", "/api/robot/heartbeat")
    job = api.wait(api.ok("POST", "/api/robot/jog", json={"joint": 0, "delta": 0.02})["id"], 20)
    assert job["status"] == "done" and job["kind"] == "jog", job
    assert job["result"]["q"][0] == pytest.approx(q0[0] + 0.02, abs=0.002)  # type: ignore[index]
    with pytest.raises(StalkbotError, match="outside"):  # past the stage's 1.5 m
        api.app.state.robot.check_jog(0, 1.0)
    r = api.client.post("/api/robot/jog", json={"joint": 3, "delta": 0.1}, headers=api.auth())
    assert r.status_code == 422
    _wait_idle(api)
