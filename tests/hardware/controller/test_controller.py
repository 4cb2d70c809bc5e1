"""The controller with the simulated robot in real time, spoken to over a real TCP connection:
the hello and its token, the e-stop latched before its acknowledgement, motions refused at once
with the reason, a jog with its progress, a cancelled drive, a motion whose client's link closes,
a malformed command, and a routine on a stalk of a field sent as packed arrays."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from hardware.controller.client import ControllerClient, Refused
from hardware.controller.core import Controller
from hardware.controller.protocol import PROTOCOL_VERSION, pack_array
from hardware.controller.run import build_controller
from hardware.controller.server import ControllerServer
from hardware.supervisor import State
from pipeline.errors import Cancelled

TOKEN = "test-token"


@dataclass
class Running:
    controller: Controller
    server: ControllerServer

    def client(self, token: str | None = TOKEN) -> ControllerClient:
        c = ControllerClient("127.0.0.1", self.server.port, token, name="test")
        c.connect()
        return c


@pytest.fixture
def running() -> Iterator[Running]:
    controller = build_controller("sim")
    server = ControllerServer(controller, "127.0.0.1", 0, TOKEN)
    controller.start()
    server.start()
    yield Running(controller, server)
    controller.close()
    server.close()


class Beats:
    """An operator's heartbeats every 0.1 s on ``client``."""

    def __init__(self, client: ControllerClient) -> None:
        self.client, self.stop = client, threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while not self.stop.wait(0.1):
            self.client.send("heartbeat")

    def __enter__(self) -> Beats:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()


def _wait(predicate: object, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _raw(port: int, *messages: dict[str, object]) -> list[dict[str, object]]:
    """Send ``messages`` on a fresh connection; the replies until it closes or goes quiet."""
    with socket.create_connection(("127.0.0.1", port), timeout=2) as sock:
        for m in messages:
            sock.sendall(json.dumps(m).encode() + b"\n")
        data = b""
        try:
            while chunk := sock.recv(1 << 16):
                data += chunk
        except TimeoutError:
            pass
    return [json.loads(line) for line in data.splitlines() if line.strip()]


def test_a_client_says_hello_with_the_token_first(running: Running) -> None:
    port = running.server.port
    replies = _raw(port, {"op": "heartbeat", "id": 1})
    assert replies == [{"type": "ack", "id": 1, "ok": False,
                        "error": "say hello first (with the protocol version)"}]  # fmt: skip
    replies = _raw(port, {"op": "hello", "id": 1, "version": PROTOCOL_VERSION, "token": "nope"})
    assert replies[0]["ok"] is False and "token" in str(replies[0]["error"])
    replies = _raw(port, {"op": "hello", "id": 1, "version": 99, "token": TOKEN})
    assert replies[0]["ok"] is False and "protocol version 99" in str(replies[0]["error"])
    with pytest.raises(Refused, match="token"):
        running.client(token=None)
    hello = running.client().hello
    assert hello["backend"] == "sim" and hello["config"]["gains"]["rate_hz"] == 250.0


def test_an_estop_latches_before_its_acknowledgement(running: Running) -> None:
    client = running.client()
    t0 = time.monotonic()
    ack = client.request("estop", detail="test")
    t1 = time.monotonic()
    assert ack["state"] == "estopped" and t0 <= ack["latched_monotonic_s"] <= t1
    assert ack["snapshot"]["state"] == "estopped" and ack["snapshot"]["fault"] == "estop"
    assert running.controller.supervisor.state is State.ESTOPPED
    assert client.state["state"] == "estopped"  # the acknowledgement's snapshot is kept


def test_motions_are_refused_at_once_with_the_reason(running: Running) -> None:
    client = running.client()
    client.request("estop")
    with pytest.raises(Refused, match=r"estopped .*reset it first"):
        client.start_motion("jog", joint=0, delta=0.01)
    client.request("reset")
    with Beats(client):
        client.wait_motion(client.start_motion("jog", joint=0, delta=0.45))  # to 1.05 m
    with pytest.raises(Refused, match=r"joint 0 would go to 1\.55. m, outside 0\.100-1\.500"):
        client.start_motion("jog", joint=0, delta=0.5)
    with pytest.raises(Refused, match="reach"):
        client.start_motion("measure", target_robot_m=[3.0, 3.0, 3.0])
    with pytest.raises(Refused, match=r"malformed.*target_robot_m"):
        client.request("measure", target_robot_m=[0, 1])
    with Beats(client):
        slow = client.start_motion("move", x_m=2.0)
        with pytest.raises(Refused, match="busy"):
            client.start_motion("jog", joint=0, delta=0.01)
        with pytest.raises(Refused, match="still running"):
            client.request("reset")
        client.request("estop")
        with pytest.raises(Exception, match="the drive stopped"):
            client.wait_motion(slow)


def test_a_jog_reports_its_progress_and_its_end(running: Running) -> None:
    client = running.client()
    seen: list[float] = []
    q0 = client.state["q"][0]
    with Beats(client):
        motion = client.start_motion("jog", progress=lambda f, m: seen.append(f), joint=0,
                                     delta=0.05)  # fmt: skip
        result = client.wait_motion(motion)
    assert result["q"][0] == pytest.approx(q0 + 0.05, abs=0.002)
    assert seen and seen == sorted(seen) and seen[-1] <= 1.0
    assert running.controller.supervisor.state is State.INACTIVE


def test_a_cancelled_drive_stops_where_it_is(running: Running) -> None:
    client = running.client()
    with Beats(client):
        motion = client.start_motion("move", x_m=2.0)
        time.sleep(0.3)
        client.request("cancel", motion=motion.id)
        with pytest.raises(Cancelled, match="drive cancelled at x"):
            client.wait_motion(motion)
    x = running.controller.pose[0, 3]
    assert 0.05 < x < 0.5 and running.controller.busy is None


def test_a_motion_stops_when_the_link_of_its_client_closes(running: Running) -> None:
    client = running.client()
    watcher = running.client()
    with Beats(client):
        client.start_motion("jog", joint=2, delta=0.5)
        _wait(lambda: running.controller.busy is not None)
        time.sleep(0.1)
        t0 = time.monotonic()
        client.close()
        _wait(lambda: running.controller.supervisor.state is State.FAULT, timeout_s=0.5)
    assert time.monotonic() - t0 < 0.2
    assert running.controller.supervisor.fault_name == "link_lost"
    _wait(lambda: running.controller.busy is None)
    _wait(lambda: abs(running.controller.robot.qd[2]) < 0.01, timeout_s=2.0)
    assert watcher.state["fault"] == "link_lost"  # the others are told


def test_a_malformed_command_is_answered_and_the_link_stays(running: Running) -> None:
    port = running.server.port
    hello = {"op": "hello", "id": 1, "version": PROTOCOL_VERSION, "token": TOKEN}
    with socket.create_connection(("127.0.0.1", port), timeout=2) as sock:
        sock.sendall(json.dumps(hello).encode() + b"\n{not json\n")
        sock.sendall(b'{"op": "heartbeat", "id": 7}\n')
        replies: list[dict[str, object]] = []
        buf = b""
        while len([r for r in replies if r.get("type") == "ack"]) < 3:
            buf += sock.recv(1 << 16)
            *lines, rest = buf.split(b"\n")
            buf = rest
            replies += [json.loads(line) for line in lines if line.strip()]
    acks = [r for r in replies if r.get("type") == "ack"]
    assert acks[0]["ok"] is True
    assert acks[1]["ok"] is False and "malformed" in str(acks[1]["error"])
    assert acks[2] == {"type": "ack", "id": 7, "ok": True}


def test_a_routine_grips_the_stalk_of_its_field(running: Running) -> None:
    client = running.client()
    # one upright 22 mm stalk 0.42 m to the robot's left at x = 1 m, a flat ground
    stalks = np.array([[1.0, 0.42, 0.0, 1.0, 0.42, 2.0, 0.011, 76.0]])
    gx = np.linspace(-1.0, 4.0, 11)
    field = {
        "dataset_id": 1,
        "profile": "s7",
        "x_range_m": [0.0, 3.0],
        "stalks": pack_array(stalks),
        "leaf_points": pack_array(np.zeros((0, 3))),
        "leaf_sizes": pack_array([], dtype="<i8"),
        "ground": pack_array(np.column_stack([gx, np.zeros_like(gx)])),
        "x_m": 1.0,
    }
    client.request("field", **field)
    assert running.controller.pose[0, 3] == pytest.approx(1.0)
    bad = {**field, "leaf_sizes": pack_array([3], dtype="<i8")}
    with pytest.raises(Refused, match="sizes do not add up"):
        client.request("field", **bad)
    with Beats(client):
        motion = client.start_motion("measure", target_robot_m=[0.0, 0.42, 0.6])
        reading = client.wait_motion(motion)
    assert reading["outcome"] == "measured", reading["reason"]
    assert reading["diameter_m"] == pytest.approx(0.022, abs=0.001)
    assert reading["peak_force_n"] > 0 and reading["arrays"]["force_trace_n"]["shape"][0] > 100
