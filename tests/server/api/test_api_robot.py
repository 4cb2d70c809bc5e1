"""The simulated robot behind the API, through its controller process: its state, the e-stop
(a viewer's accepted, latched before the answer), motions refused at once while e-stopped,
busy or out of limits (409 with the controller's reason), the reset (operators only), a drive
along the row as a job, and the safety paths in real time: an e-stop from a second client
during a drive and during a jog, an arm motion and a drive whose operator falls silent, a
cancelled drive, e-stops and heartbeats on the state WebSocket, and the event log."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from api_support import CYLINDER_FAST, Api, Heartbeat, upload


@pytest.fixture
def robot(api: Api) -> Iterator[Api]:
    """The shared app's robot, reset before and after the test."""
    api.ok("POST", "/api/robot/estop", "viewer")
    _wait_idle(api)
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


def _wait_busy(api: Api, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _state(api)["busy"] is None:
        assert time.monotonic() < deadline, "the motion never started"
        api.ok("POST", "/api/robot/heartbeat")
        time.sleep(0.02)


def test_state_estop_reset_and_refused_motions(robot: Api) -> None:
    api = robot
    state = _state(api)
    assert state["state"] == "inactive" and state["busy"] is None, state
    assert len(state["q"]) == 3 and len(state["qd"]) == 3  # type: ignore[arg-type]
    assert state["controller"]["alive"] and state["controller"]["pid"] > 0  # type: ignore[index]
    deadline = time.monotonic() + 2
    while _state(api)["loop"]["ticks"] == 0:  # type: ignore[index]
        assert time.monotonic() < deadline, "the controller's loop does not run"
        time.sleep(0.05)

    ack = api.ok("POST", "/api/robot/estop", "viewer")
    assert ack["ok"] and ack["state"] == "estopped" and ack["latched"] is True, ack
    assert _state(api)["state"] == "estopped"
    refused = [
        ("/api/robot/move", {"x": 0.2}),
        ("/api/robot/measure", {"target": [0.4, 0, 0.5]}),
        ("/api/robot/jog", {"joint": 0, "delta": 0.01}),
    ]
    for path, body in refused:
        r = api.client.post(path, json=body, headers=api.auth())
        assert r.status_code == 409 and "reset it first" in r.json()["detail"], r.text
    for role in ("viewer", "labeller"):
        r = api.client.post("/api/robot/reset", headers=api.auth(role))
        assert r.status_code == 403 and "operator" in r.json()["detail"]
    assert _state(api)["state"] == "estopped"
    ack = api.ok("POST", "/api/robot/reset")
    assert ack["state"] == "inactive" and _state(api)["state"] == "inactive"

    r = api.send_json("POST", "/api/robot/move", {"x": float("inf")})
    assert r.status_code == 422 and "x" in r.text
    r = api.client.post("/api/robot/measure", json={"target": [5, 5, 5]}, headers=api.auth())
    assert r.status_code == 409 and "reach" in r.json()["detail"], r.text
    r = api.client.post("/api/robot/heartbeat", headers=api.auth("labeller"))
    assert r.status_code == 403


def test_a_drive_along_the_row(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 0.1})["id"]
    job = api.wait(job_id, timeout_s=20)
    assert job["status"] == "done" and job["kind"] == "move", job
    assert job["result"]["x_m"] == pytest.approx(x0 + 0.1)
    assert float(_state(api)["x_m"]) == pytest.approx(x0 + 0.1)  # type: ignore[arg-type]


def test_an_estop_from_a_second_client_stops_a_drive(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 2.0})["id"]
    _wait_busy(api)
    r = api.client.post("/api/robot/move", json={"x": x0}, headers=api.auth())
    assert r.status_code == 409 and "busy" in r.json()["detail"]
    api.ok("POST", "/api/robot/heartbeat")
    time.sleep(0.2)
    ack = api.ok("POST", "/api/robot/estop", "labeller")
    assert ack["latched"] and ack["state"] == "estopped"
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
    assert state["state"] == "fault" and state["fault"] == "heartbeat_timeout", state
    # 0.5 s of silence at 0.5 m/s: about 0.25 m, stopped well inside the 3 m asked for
    assert elapsed < 3.0 and float(state["x_m"]) < x0 + 0.5, (elapsed, state)  # type: ignore[arg-type]


def test_jog_within_limits_and_refused_past_them(robot: Api) -> None:
    api = robot
    q0 = _state(api)["q"]
    with Heartbeat(api):
        job = api.wait(api.ok("POST", "/api/robot/jog", json={"joint": 0, "delta": 0.45})["id"])
        assert job["status"] == "done" and job["kind"] == "jog", job
        assert job["result"]["q"][0] == pytest.approx(q0[0] + 0.45, abs=0.002)  # type: ignore[index]
        r = api.client.post("/api/robot/jog", json={"joint": 0, "delta": 0.5}, headers=api.auth())
        assert r.status_code == 409 and "outside" in r.json()["detail"], r.text  # past 1.5 m
        r = api.client.post("/api/robot/jog", json={"joint": 3, "delta": 0.1}, headers=api.auth())
        assert r.status_code == 422
        back = api.ok("POST", "/api/robot/jog", json={"joint": 0, "delta": -0.45})["id"]
        assert api.wait(back, 20)["status"] == "done"


def test_an_estop_from_a_second_client_stops_a_jog(robot: Api) -> None:
    api = robot
    with Heartbeat(api):
        job_id = api.ok("POST", "/api/robot/jog", json={"joint": 2, "delta": 0.5})["id"]
        _wait_busy(api)
        ack = api.ok("POST", "/api/robot/estop", "viewer")
    assert ack["latched"] and ack["state"] == "estopped", ack
    job = api.wait(job_id, timeout_s=10)
    assert job["status"] == "failed" and "estop" in job["error"], job
    time.sleep(0.3)  # the drives brake to rest
    state = _state(api)
    assert state["state"] == "estopped" and state["busy"] is None
    assert abs(float(state["qd"][2])) < 0.05, state  # type: ignore[index]


def test_a_measure_whose_operator_falls_silent_stops_in_time(robot: Api) -> None:
    api = robot
    api.ok("POST", "/api/robot/heartbeat")
    t0 = time.monotonic()
    job_id = api.ok("POST", "/api/robot/measure", json={"target": [0.0, 0.42, 0.6]})["id"]
    job = api.wait(job_id, timeout_s=20)
    assert job["status"] == "done", job  # a routine that faults still ends with its reading
    reading = job["result"]
    assert reading["outcome"] == "fault" and reading["reason"].startswith("heartbeat_timeout")
    state = _state(api)
    assert state["state"] == "fault" and state["fault"] == "heartbeat_timeout", state
    # silent from the start: the watchdog stops it after 0.5 s, and the wind-down follows
    assert time.monotonic() - t0 < 3.0
    stopped = [e for e in reading["events"] if e["name"] == "heartbeat_timeout"]
    assert stopped and 0.5 <= stopped[0]["t_s"] < 0.7, reading["events"]


def test_a_cancelled_drive_stops_where_it_is(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 2.0})["id"]
    _wait_busy(api)
    api.ok("POST", f"/api/jobs/{job_id}/cancel")
    job = api.wait(job_id, timeout_s=10)
    assert job["status"] == "cancelled", job
    state = _state(api)
    assert state["state"] == "inactive" and state["busy"] is None, state
    assert x0 < float(state["x_m"]) < x0 + 1.0  # type: ignore[arg-type]


def test_estop_and_heartbeats_on_the_state_websocket(robot: Api) -> None:
    api = robot
    with api.client.websocket_connect(
        f"/api/robot/ws?token={api.tokens['viewer']}&rate_hz=50"
    ) as viewer:
        assert "state" in viewer.receive_json()
        viewer.send_json({"op": "heartbeat"})
        ack = _ack(viewer)
        assert ack["ok"] is False and "operator" in ack["error"], ack
        viewer.send_json({"op": "estop"})
        ack = _ack(viewer)
        assert ack["ok"] and ack["latched"] and ack["state"] == "estopped", ack
        viewer.send_json({"op": "fly"})
        assert _ack(viewer)["ok"] is False
    assert _state(api)["state"] == "estopped"
    api.ok("POST", "/api/robot/reset")

    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    with api.client.websocket_connect(f"/api/robot/ws?token={api.tokens['operator']}") as ws:
        ws.send_json({"op": "heartbeat"})
        assert _ack(ws)["ok"] is True
        job_id = api.ok("POST", "/api/robot/move", json={"x": x0 + 0.3})["id"]
        t_end = time.monotonic() + 10
        while api.ok("GET", f"/api/jobs/{job_id}", "viewer")["status"] in ("queued", "running"):
            assert time.monotonic() < t_end
            ws.send_json({"op": "heartbeat"})  # the console's heartbeats, on the stream
            _ack(ws)
            time.sleep(0.1)
    assert api.wait(job_id)["status"] == "done"


def _ack(ws: object) -> dict[str, object]:
    """The next acknowledgement on the stream (state messages in between skipped)."""
    for _ in range(500):
        message = ws.receive_json()  # type: ignore[attr-defined]
        if message.get("type") == "ack":
            return message  # type: ignore[no-any-return]
    raise AssertionError("no acknowledgement on the state stream")


def test_the_event_log_keeps_estops_resets_and_faults(robot: Api) -> None:
    api = robot
    api.ok("POST", "/api/robot/estop", "labeller")
    api.ok("POST", "/api/robot/reset")
    deadline = time.monotonic() + 5
    while True:
        items = api.ok("GET", "/api/robot/events?limit=20", "viewer")["items"]
        names = [(e["name"], e["state"]) for e in items]
        if ("reset", "inactive") in names and ("estop", "estopped") in names:
            break
        assert time.monotonic() < deadline, names
        time.sleep(0.05)
    by_api = [e for e in items if e["name"] == "estop" and e["detail"].startswith("api")]
    assert by_api and by_api[0]["detail"].startswith("api: labeller"), items
    assert by_api[0]["user_id"] is not None
    assert _state(api)["log_backlog"] == 0 and _state(api)["log_error"] is None


def test_routines_hold_while_the_api_process_is_busy(robot: Api, stalk_ply: Path) -> None:
    """The app runs in this process: threads hammering it and a pipeline run (its job) keep it
    busy, and the routines still see no comm or heartbeat fault (the loop is elsewhere)."""
    api = robot
    plot = api.ok("POST", "/api/plots", json={"row": "busy", "plot": "1"})
    cloud = upload(api, stalk_ply, name="busy.ply").json()  # its own: others count their runs
    stop = threading.Event()
    first_event = api.ok("GET", "/api/robot/events?limit=1", "viewer")["items"][0]["id"]

    def poll() -> None:
        while not stop.is_set():
            api.client.get("/api/robot/state", headers=api.auth("viewer"))

    def write(i: int) -> None:
        j = 0
        while not stop.is_set():
            body = {"plot_id": plot["id"], "force_n": 70.0, "request_id": f"busy-{i}-{j}"}
            api.client.post("/api/readings", json=body, headers=api.auth("labeller"))
            j += 1

    def detect() -> None:
        body = {"cloud_id": cloud["id"], "pipeline": "cylinder",
                "params": CYLINDER_FAST, "up": [0, -1, 0]}  # fmt: skip
        while not stop.is_set():
            api.wait(api.ok("POST", "/api/runs", json=body)["id"])

    load = [threading.Thread(target=poll, daemon=True) for _ in range(8)]
    load += [threading.Thread(target=write, args=(i,), daemon=True) for i in range(2)]
    load.append(threading.Thread(target=detect, daemon=True))
    for t in load:
        t.start()
    try:
        with Heartbeat(api):
            readings = []
            for _ in range(3):
                job_id = api.ok("POST", "/api/robot/measure", json={"target": [0.0, 0.42, 0.6]})
                readings.append(api.wait(job_id["id"], timeout_s=60))
    finally:
        stop.set()
        for t in load:
            t.join(timeout=30)
    for job in readings:
        assert job["status"] == "done" and job["result"]["outcome"] != "fault", job
    time.sleep(0.3)  # the event log stores in the background
    events = api.ok("GET", "/api/robot/events?limit=1000", "viewer")["items"]
    faults = [e for e in events if e["id"] > first_event and e["state"] == "fault"]
    assert faults == [], faults


def test_a_viewers_heartbeats_do_not_keep_a_drive_going(robot: Api) -> None:
    api = robot
    x0 = float(_state(api)["x_m"])  # type: ignore[arg-type]
    with Heartbeat(api, role="viewer"):  # refused (403): they never reach the controller
        job = api.wait(api.ok("POST", "/api/robot/move", json={"x": x0 + 3.0})["id"], 10)
    assert job["status"] == "failed" and "heartbeat lost" in job["error"], job
    assert _state(api)["fault"] == "heartbeat_timeout"
