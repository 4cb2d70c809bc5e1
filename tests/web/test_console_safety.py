"""The console's safety paths end to end, in headless Chromium (Debian's, driven by Playwright)
against a real ``stalkbot serve``: the Space key and the E-STOP button, each pressed during a
jog and during a measure started from the Robot page's controls (the page sends the heartbeats
meanwhile). Each time the server latches the e-stop (its state says ``estopped``), both of the
console's paths reached it (a message on the state WebSocket and the route: two e-stops in the
event log), the motion's job ends failed or with an outcome naming the e-stop, and the page's
Reset button brings the robot back to inactive.

The measure's target is a label on a twin frame's cloud (a cloud with a pose), placed where the
arm reaches. The jog buttons step at most 0.05 (about 0.2 s of motion, shorter than a browser
driven from outside reliably sees it start); the test gives the button it clicks the largest
step the server takes (0.5 m of stage, about 0.55 s), the page's own handler and route
unchanged."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from playwright.sync_api import sync_playwright

from hardware.controller.field import planar_pose
from server.bench.console import CHROMIUM, CHROMIUM_ARGS
from server.bench.serving import Served, serve

pytestmark = pytest.mark.slow

REACHABLE_M = (0.0, 0.42, 0.6)
"""A target in the robot frame the arm reaches (as the API's robot tests measure)."""
JOB_S = 180.0


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with serve(tmp_path_factory.mktemp("console-safety") / "data") as s:
        assert s.token is not None
        yield s


@pytest.fixture(scope="module")
def http(served: Served) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=served.url, headers=served.headers(), timeout=10) as client:
        yield client


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if shutil.which(str(CHROMIUM)) is None:
        pytest.fail(f"{CHROMIUM} is missing: scripts/setup.sh installs Debian's chromium")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any, served: Served, http: httpx.Client) -> Iterator[Any]:
    """The console logged in on the Robot page, the robot reset and at rest; the page's context
    closed afterwards whatever happens (its heartbeats would keep another test's motion)."""
    _reset(http)
    context = browser.new_context()
    p = context.new_page()
    p.goto(f"{served.url}/?token={served.token}")
    p.locator("#user").get_by_text("operator").wait_for()
    p.locator("button[data-tab=robot]").click()
    yield p
    context.close()
    _reset(http)


def _ok(r: httpx.Response) -> Any:
    assert r.is_success, (r.request.url, r.status_code, r.text)
    return r.json()


def _state(http: httpx.Client) -> dict[str, Any]:
    return _ok(http.get("/api/robot/state"))  # type: ignore[no-any-return]


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        time.sleep(0.05)


def _reset(http: httpx.Client) -> None:
    _ok(http.post("/api/robot/estop"))
    _wait(lambda: _state(http)["busy"] is None, 10, "the robot at rest")
    _ok(http.post("/api/robot/reset"))


@pytest.fixture(scope="module")
def reachable_label(http: httpx.Client) -> int:
    """A label on the cloud of a one-frame twin whose middle is at :data:`REACHABLE_M` in the
    robot frame (the robot stands where it is: the tests drive nowhere)."""
    twin = {"profile": "s7", "frames": 1, "scale": 0.1, "row_length_m": 2.0, "stereo": False}
    job_id = _ok(http.post("/api/datasets/twin", json=twin))["id"]
    deadline = time.monotonic() + JOB_S
    while (job := _ok(http.get(f"/api/jobs/{job_id}")))["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.2)
    assert job["status"] == "done", job
    frame = _ok(http.get(f"/api/datasets/{job['result']['dataset_id']}"))["frame_list"][0]
    s = _state(http)
    T_world_robot = planar_pose(s["x_m"], s["y_m"], s["yaw_rad"], s["z_m"])
    target = T_world_robot @ np.array([*REACHABLE_M, 1.0])
    mid = (np.linalg.inv(np.asarray(frame["pose"])) @ target)[:3]
    half = np.array([0.0, 0.0, 0.1])
    body = {"cloud_id": frame["cloud_id"], "base": (mid - half).tolist(),
            "top": (mid + half).tolist(), "radius": 0.01}  # fmt: skip
    return int(_ok(http.post("/api/labels", json=body))["id"])


def _api_estops(http: httpx.Client) -> list[int]:
    """The ids of the event log's e-stops sent through the API (the route or the stream)."""
    items = _ok(http.get("/api/robot/events", params={"limit": 50}))["items"]
    return [e["id"] for e in items if e["name"] == "estop" and e["detail"].startswith("api")]


def _wait_busy(page: Any, what: str) -> None:
    """Until the page shows the robot busy with ``what`` (polled every 10 ms: a locator's
    waits back off to half a second, most of a jog)."""
    page.wait_for_function(
        "(what) => document.querySelector('[data-testid=robot-state]').textContent"
        ".includes(`(${what}`)",
        arg=what,
        polling=10,
        timeout=5000,
    )


def _press(page: Any, how: str) -> None:
    if how == "space":
        page.keyboard.press("Space")
    else:
        page.get_by_test_id("estop").click()


def _latched_by_the_console(page: Any, http: httpx.Client, how: str, before: list[int]) -> None:
    """Press the e-stop ``how``; the server latches it, through both of the page's paths."""
    t0 = time.monotonic()
    _press(page, how)
    _wait(lambda: _state(http)["state"] == "estopped", 2, "the server latched the e-stop")
    latency = time.monotonic() - t0
    state = _state(http)
    assert state["fault"] == "estop" and "e-stop by" in state["fault_detail"], state
    # the stream's message and the route's POST: each is latched, each logged
    _wait(lambda: len(set(_api_estops(http)) - set(before)) >= 2, 5, "both e-stop paths")
    assert latency < 2.0
    page.wait_for_function(
        "() => document.querySelector('[data-testid=robot-state]').textContent"
        ".startsWith('estopped')"
    )


def _newest_job(http: httpx.Client, kind: str) -> int:
    items = _ok(http.get("/api/jobs", params={"kind": kind, "limit": 1}))["items"]
    return int(items[0]["id"]) if items else 0


def _started_job(http: httpx.Client, kind: str, after: int) -> int:
    """The one job of ``kind`` the page started since job ``after``."""
    items = _ok(http.get("/api/jobs", params={"kind": kind, "limit": 10}))["items"]
    new = [int(j["id"]) for j in items if int(j["id"]) > after]
    assert len(new) == 1, items
    return new[0]


def _ended(http: httpx.Client, job_id: int) -> dict[str, Any]:
    deadline = time.monotonic() + 20
    while (job := _ok(http.get(f"/api/jobs/{job_id}")))["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.05)
    return job  # type: ignore[no-any-return]


def _reset_from_the_page(page: Any, http: httpx.Client) -> None:
    page.get_by_test_id("estop-reset").click()
    _wait(lambda: _state(http)["state"] == "inactive", 5, "reset from the page")
    page.wait_for_function(
        "() => document.querySelector('[data-testid=robot-state]').textContent"
        ".startsWith('inactive')"
    )


JOG_TRIES = 3
"""Presses that landed after the jog had ended (a machine too loaded for the test to see the
0.55 s jog in time) are tried again, at most this many times in all."""


@pytest.mark.parametrize("how", ["space", "button"])
def test_console_estop_during_a_jog(page: Any, http: httpx.Client, how: str) -> None:
    page.locator("#jog-joint").select_option("0")
    for attempt in range(1, JOG_TRIES + 1):
        step = 0.5 if float(_state(http)["q"][0]) < 0.9 else -0.5  # the stage: 0 to 1.5 m
        button = page.locator(f"button.jog[data-delta='{0.05 if step > 0 else -0.05}']")
        button = button.element_handle()  # the same button once its step is changed
        button.evaluate("(b, step) => { b.dataset.delta = String(step); }", step)
        before, last = _api_estops(http), _newest_job(http, "jog")
        button.click()
        _wait_busy(page, "jog")
        _latched_by_the_console(page, http, how, before)
        job = _ended(http, _started_job(http, "jog", last))
        button.evaluate("(b, step) => { b.dataset.delta = String(step); }", step / 10)
        if job["status"] == "failed" or attempt == JOG_TRIES:
            break
        _reset_from_the_page(page, http)
    # failed on the e-stop, not done: it landed while the stage moved
    assert job["status"] == "failed" and "estop" in job["error"], (attempt, job)
    page.locator("#robot-error").get_by_text("estop").wait_for()  # the page says why
    _reset_from_the_page(page, http)


@pytest.mark.parametrize("how", ["space", "button"])
def test_console_estop_during_a_measure(
    page: Any, http: httpx.Client, reachable_label: int, how: str
) -> None:
    readings = _ok(http.get("/api/readings"))["total"]
    page.locator("#measure-label").fill(str(reachable_label))
    before, last = _api_estops(http), _newest_job(http, "measure")
    page.locator("#measure-label-go").click()
    _wait_busy(page, "penetrometer")
    time.sleep(0.5)  # on the way to the stalk
    _latched_by_the_console(page, http, how, before)
    job = _ended(http, _started_job(http, "measure", last))
    if job["status"] == "done":  # a routine that stops still ends with its reading
        result = job["result"]
        assert result["outcome"] != "ok" and "estop" in result["reason"], result
        assert _ok(http.get("/api/readings"))["total"] == readings + 1
    else:
        assert job["status"] == "failed" and "estop" in job["error"], job
    _reset_from_the_page(page, http)


def test_console_store_banner_while_the_store_is_locked(
    served: Served, page: Any, http: httpx.Client
) -> None:
    """The store refusing writes (another process holds SQLite's write lock): the page shows the
    degraded store in a banner, and its E-STOP still latches; the banner goes once the robot's
    events are stored again."""
    import sqlite3

    banner = page.get_by_test_id("store-banner")
    assert banner.is_hidden()
    conn = sqlite3.connect(served.data / "stalkbot.db", timeout=30, isolation_level=None)
    try:
        conn.execute("BEGIN EXCLUSIVE")
        page.get_by_test_id("estop").click()
        _wait(lambda: _ok(http.get("/api/robot/state"))["state"] == "estopped", 5, "latched")
        banner.get_by_text("The store is refusing writes").wait_for(timeout=30_000)
        assert "The e-stop still works" in (banner.text_content() or "")
        http.post("/api/robot/reset")
        page.keyboard.press("Space")
        _wait(lambda: _ok(http.get("/api/robot/state"))["state"] == "estopped", 5, "latched")
    finally:
        conn.execute("ROLLBACK")
        conn.close()
    banner.wait_for(state="hidden", timeout=30_000)
