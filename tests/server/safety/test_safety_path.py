"""The safety path against a real ``stalkbot serve``: an e-stop latched through it (the token as a
header or as the body, so a browser needs no preflight), heartbeats for operators only, its
WebSocket, CORS, and the e-stop latched while the API process is frozen; a safety path that
died is reported in the state and started again by an operator's reset."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from hardware.controller.run import CONNECTIONS_PRIORITY
from server.bench.serving import Served, add_user, serve
from server.safety.__main__ import SAFETY_PRIORITY

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with serve(tmp_path_factory.mktemp("safety") / "data") as s:
        yield s


def _api(served: Served, method: str, path: str, token: str | None = None) -> httpx.Response:
    return httpx.request(method, served.url + path, headers=served.headers(token), timeout=10)


def _safety(served: Served) -> str:
    url = _api(served, "GET", "/api/robot/safety").json()["url"]
    assert url is not None
    return str(url)


def _state(served: Served) -> dict[str, object]:
    return _api(served, "GET", "/api/robot/state").json()  # type: ignore[no-any-return]


def test_an_estop_through_the_safety_path(served: Served) -> None:
    url = _safety(served)
    assert httpx.get(f"{url}/health").json() == {"status": "ok", "linked": True}
    for send in (
        lambda: httpx.post(f"{url}/estop", headers=served.headers()),
        lambda: httpx.post(f"{url}/estop", content=served.token),  # the browser's way
    ):
        t0 = time.monotonic()
        r = send()
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "*"
        ack = r.json()
        assert ack["latched"] is True and ack["state"] == "estopped"
        assert t0 < ack["latched_at_s"] < time.monotonic()
        assert _state(served)["state"] == "estopped"
        _api(served, "POST", "/api/robot/reset")
    deadline = time.monotonic() + 5
    while True:
        events = _api(served, "GET", "/api/robot/events?limit=10").json()["items"]
        if any(e["detail"] == "e-stop by operator (safety path)" for e in events):
            break
        assert time.monotonic() < deadline, events
        time.sleep(0.1)
    r = httpx.post(f"{url}/estop", content=b"not a token")
    assert r.status_code == 401 and "known token" in r.json()["detail"]
    assert _state(served)["state"] == "inactive"
    pre = httpx.options(f"{url}/estop", headers={"Origin": "http://elsewhere:9"})
    assert pre.status_code == 204 and "Authorization" in pre.headers["access-control-allow-headers"]


def test_heartbeats_and_the_websocket(served: Served) -> None:
    url = _safety(served)
    viewer = add_user(served.data, "safety-viewer", "viewer")
    assert httpx.post(f"{url}/heartbeat", headers=served.headers()).json() == {"ok": True}
    r = httpx.post(f"{url}/heartbeat", headers=served.headers(viewer))
    assert r.status_code == 403 and "operator" in r.json()["detail"]  # a user added since it began
    ws_url = url.replace("http", "ws")
    with connect(f"{ws_url}/ws?token={viewer}") as ws:
        ws.send(json.dumps({"op": "heartbeat"}))
        assert json.loads(ws.recv())["ok"] is False
        ws.send(json.dumps({"op": "estop"}))
        ack = json.loads(ws.recv())
        assert ack["ok"] and ack["latched"] and ack["state"] == "estopped", ack
    _api(served, "POST", "/api/robot/reset")
    with connect(f"{ws_url}/ws?token={served.token}") as ws:
        ws.send(json.dumps({"op": "heartbeat"}))
        assert json.loads(ws.recv()) == {"type": "ack", "op": "heartbeat", "ok": True}
    with pytest.raises(Exception, match="403"), connect(f"{ws_url}/ws?token=nope") as ws:
        ws.recv()


def test_fault_api_frozen_the_safety_path_still_latches(served: Served) -> None:
    url = _safety(served)
    os.kill(served.process.pid, signal.SIGSTOP)  # the API process hangs
    try:
        t0 = time.monotonic()
        ack = httpx.post(f"{url}/estop", headers=served.headers(), timeout=5).json()
        assert ack["latched"] is True and ack["latched_at_s"] - t0 < 1.0
    finally:
        os.kill(served.process.pid, signal.SIGCONT)
    assert _state(served)["state"] == "estopped"
    _api(served, "POST", "/api/robot/reset")


def test_every_thread_of_the_safety_path_runs_under_the_controller_and_over_the_api(
    served: Served,
) -> None:
    pid = _safety_pid(served)
    if os.geteuid() != 0:
        pytest.skip("real-time priority needs root (CI runs as root)")
    threads = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    assert len(threads) > 1  # the server's and the controller link's at least
    for tid in threads:
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO, tid
        assert os.sched_getparam(tid).sched_priority == SAFETY_PRIORITY, tid
    assert 0 < SAFETY_PRIORITY < CONNECTIONS_PRIORITY
    assert os.sched_getscheduler(served.process.pid) == os.SCHED_OTHER  # the API process


def test_fault_safety_path_killed_is_reported_and_reset_starts_it(served: Served) -> None:
    safety_pid = _safety_pid(served)
    os.kill(safety_pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while _state(served)["safety_path"] is not False:
        assert time.monotonic() < deadline, "the state still says the safety path runs"
        time.sleep(0.05)
    assert _api(served, "GET", "/api/robot/safety").json() == {"url": None, "alive": False}
    assert _api(served, "POST", "/api/robot/estop").json()["latched"]  # the API's path stays
    _api(served, "POST", "/api/robot/reset")
    assert _state(served)["safety_path"] is True
    url = _safety(served)
    deadline = time.monotonic() + 5
    while not httpx.get(f"{url}/health").json()["linked"]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert httpx.post(f"{url}/estop", headers=served.headers()).json()["latched"]
    _api(served, "POST", "/api/robot/reset")


def _safety_pid(served: Served) -> int:
    """The safety path's process: the server's child running ``server.safety``."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == served.process.pid and b"server.safety" in cmdline:
            return int(entry.name)
    raise AssertionError("no safety path process under the server")
