"""The 3-D view in the console, in headless Chromium drawing WebGL in software (Debian's chromium,
driven by Playwright) against a real ``stalkbot serve``: the view's frame is of another site
than the console, so Chromium runs it in a renderer process of its own (a busy loop in it does
not hold up the console's timers); and with a million-point cloud drawn in it, the console's
e-stop still reaches the server at once (five clicks, each within a second)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import sync_playwright

from server.bench.console import CHROMIUM, CHROMIUM_ARGS, DRAWN_JS, _centre, _cloud
from server.bench.serving import Served, serve

pytestmark = pytest.mark.slow

CLOUD_POINTS = 1_000_000
ESTOP_BOUND_S = 1.0
"""Click to latched, the test's bound: the target is 100 ms at p99; a view in the console's
own process took many seconds or never got there."""


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with pytest.MonkeyPatch.context() as env:
        # the whole cloud drawn, no budget: the view as heavy as it gets
        env.setenv("STALKBOT_VIEWER_MAX_POINTS", str(CLOUD_POINTS))
        env.setenv("STALKBOT_WARM_WORKERS", "false")  # no jobs here: no worker processes
        with serve(tmp_path_factory.mktemp("viewer") / "data") as s:
            assert s.token is not None
            yield s


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if shutil.which(str(CHROMIUM)) is None:
        pytest.fail(f"{CHROMIUM} is missing: scripts/setup.sh installs Debian's chromium")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(served: Served, browser: Any) -> Iterator[Any]:
    """The console logged in, in a context of its own, on the 3-D view tab with the view
    loaded."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    p = context.new_page()
    p.goto(f"{served.url}/?token={served.token}")
    p.locator("#user").get_by_text("operator").wait_for()
    p.locator("button[data-tab=view]").click()
    p.frame_locator("#viewer").locator("canvas").first.wait_for(timeout=60_000)
    yield p
    context.close()


def _view(page: Any) -> Any:
    frame = page.locator("#viewer").element_handle().content_frame()
    assert frame is not None
    return frame


def test_the_view_runs_in_a_process_of_its_own(served: Served, browser: Any, page: Any) -> None:
    src = page.locator("#viewer").get_attribute("src")
    assert src.startswith("http://localhost:") and served.url.startswith("http://127.0.0.1:")
    assert page.locator("#view-note").text_content() == ""
    cdp = browser.new_browser_cdp_session()
    targets = cdp.send("Target.getTargets")["targetInfos"]
    # an out-of-process frame is a target of its own; a frame in its page's process is not
    assert any(t["type"] == "iframe" and t["url"].startswith(src) for t in targets), targets
    page.evaluate(
        "() => { window.__late = 0; let due = performance.now() + 20;"
        " setInterval(() => { const now = performance.now();"
        " window.__late = Math.max(window.__late, now - due); due = now + 20; }, 20); }"
    )
    _view(page).evaluate(
        "() => new Promise((done) => setTimeout(() => { const t0 = performance.now();"
        " while (performance.now() - t0 < 1500) {} done(); }, 0))"
    )
    time.sleep(0.2)
    assert page.evaluate("() => window.__late") < 500  # in one process: 1500 ms and more


def test_the_estop_latches_at_once_while_a_million_points_are_drawn(
    served: Served, page: Any, tmp_path: Path
) -> None:
    view = _view(page)
    assert view.evaluate("() => !!document.createElement('canvas').getContext('webgl2')")
    with httpx.Client(base_url=served.url, headers=served.headers(), timeout=120) as http:
        with _cloud(tmp_path / "cloud.ply", CLOUD_POINTS).open("rb") as f:
            cloud = http.post("/api/clouds", files={"file": ("cloud.ply", f)})
        assert cloud.status_code == 201, cloud.text
        view.evaluate(DRAWN_JS)
        shown = http.post("/api/viewer/show", json={"cloud_id": cloud.json()["id"]})
        assert shown.status_code == 200 and shown.json()["points_shown"] == CLOUD_POINTS
        # the view draws them all, a frame at a time (of seconds each, in software WebGL)
        view.wait_for_function(
            f"() => window.__drawn >= {CLOUD_POINTS}", timeout=60_000, polling=100
        )
        latencies = []
        x, y = _centre(page, "[data-testid=estop]")
        try:
            for _ in range(5):
                t0 = time.perf_counter()
                page.mouse.click(x, y)
                while http.get("/api/robot/state").json()["state"] != "estopped":
                    assert time.perf_counter() - t0 < 10, "the e-stop never latched"
                    time.sleep(0.005)
                latencies.append(time.perf_counter() - t0)
                assert http.post("/api/robot/reset").status_code == 200
                time.sleep(0.5)
        finally:
            http.post("/api/robot/reset")
        assert max(latencies) < ESTOP_BOUND_S, latencies
