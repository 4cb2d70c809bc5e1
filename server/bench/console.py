"""``stalkbot bench console``: the operator console in headless Chromium against a real
``stalkbot serve``, measured as an operator sees it (issue 13's targets).

- first paint: ``first-contentful-paint`` of a fresh page load (logged in by its URL), each
  load in a new browser context;
- the robot panel's update rate: state messages the page received per second;
- the 3-D view: a stored cloud of ``cloud_points`` points shown (``POST /api/viewer/show``:
  the file read, recentred and sent to the viewer's clients), timed from the request to its
  answer with the viewer's client open in the page;
- e-stop: from the console's E-STOP button clicked (a mouse click on it, as an operator's) to
  the server latched (``GET /api/robot/state`` says e-stopped, polled), each of ``estops``
  tries, with the 3-D view tab open drawing that cloud (once the view has drawn all of its
  points that it shows; the Robot page when ``cloud_points`` is 0).

Chromium is Debian's (``/usr/bin/chromium``), launched by its path; Playwright drives it. With
``--disable-gpu`` it draws WebGL in software (SwiftShader), as a laptop without a GPU does.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.errors import StalkbotError

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking"]
"""Headless, no GPU: WebGL (1 and 2) is SwiftShader's, with no flag for it."""

TARGETS = {"first_paint_s": 1.0, "cloud_shown_s": 2.0, "robot_hz": 20.0, "estop_p99_s": 0.1}
"""Issue 13's targets: first paint < 1 s, a 1 M-point cloud in the 3-D view < 2 s after its
run, the robot panel at >= 20 Hz, e-stop button to supervisor e-stopped < 100 ms (at p99, with
the 3-D view open: issue 22)."""

DRAWN_JS = """() => {
  window.__drawn = 0;
  const draw = WebGL2RenderingContext.prototype.drawArrays;
  WebGL2RenderingContext.prototype.drawArrays = function (mode, first, count) {
    if (mode === this.POINTS) window.__drawn = Math.max(window.__drawn, count);
    return draw.call(this, mode, first, count);
  };
}"""
"""Run in the view's frame: ``window.__drawn`` is then the most points one draw call drew (the
cloud's, once the view has drawn it)."""


class ConsoleBenchParams(BaseModel):
    """What ``bench console`` runs (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    loads: int = Field(5, ge=1, description="fresh page loads timed for the first paint")
    estops: int = Field(5, ge=1, description="e-stops timed (each reset after)")
    rate_s: float = Field(3.0, gt=0.0, description="how long the robot panel's rate is counted")
    cloud_points: int = Field(
        2_000_000, ge=0, description="the 3-D view's cloud, shown while the e-stops are (0: none)"
    )


def _cloud(path: Path, n: int) -> Path:
    """A synthetic stitched-row-sized cloud: ``n`` coloured points over 2 x 1 x 1.5 m."""
    from pipeline.cloud import PointCloud, write_cloud

    rng = np.random.default_rng(0)
    xyz = rng.uniform([-1.0, 0.2, -0.8], [1.0, 1.2, 0.7], (n, 3))
    rgb = rng.integers(40, 220, (n, 3), dtype=np.uint8)
    return write_cloud(PointCloud(xyz, rgb), path)


def console_bench(params: ConsoleBenchParams) -> dict[str, Any]:
    """Every figure of the module docstring, as plain data."""
    from playwright.sync_api import sync_playwright

    from server.bench.serving import serve

    if not CHROMIUM.exists():
        raise StalkbotError(f"{CHROMIUM} is missing: scripts/setup.sh installs Debian's chromium")
    figures: dict[str, Any] = {"targets": TARGETS}
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-console-") as tmp:
        work = Path(tmp)
        with serve(work / "data") as served, sync_playwright() as pw:
            if served.token is None:
                raise StalkbotError("stalkbot serve printed no token on its first start")
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            login = f"{served.url}/?token={served.token}"
            paints = []
            for _ in range(params.loads):
                context = browser.new_context()
                page = context.new_page()
                page.goto(login)
                page.locator("#user").get_by_text("operator").wait_for()
                paints.append(
                    page.evaluate(
                        "() => performance.getEntriesByName('first-contentful-paint')[0]"
                        ".startTime / 1000"
                    )
                )
                context.close()
            figures["first_paint_s"] = {"median": statistics.median(paints), "all": paints}

            page = browser.new_page()
            page.goto(login)
            page.locator("#user").get_by_text("operator").wait_for()
            page.locator("button[data-tab=robot]").click()
            page.evaluate(
                "() => { window.__n = 0; const ws = () => window.__n++;"
                " document.querySelector('#robot-kv').__observer = new MutationObserver(ws);"
                " document.querySelector('#robot-kv').__observer.observe("
                "document.querySelector('#robot-kv'), {childList: true}); }"
            )
            time.sleep(params.rate_s)
            figures["robot_hz"] = page.evaluate("() => window.__n") / params.rate_s

            if params.cloud_points:
                figures["cloud"] = _cloud_shown(served, page, work, params.cloud_points)
            figures["estop_s"] = _estops(served, page, params.estops)
            browser.close()
    return figures


def _cloud_shown(served: Any, page: Any, work: Path, points: int) -> dict[str, Any]:
    """Upload a cloud, open the 3-D view in the page, time showing the cloud there; return
    once the view has drawn all it shows of it."""
    path = _cloud(work / "cloud.ply", points)
    with httpx.Client(base_url=served.url, headers=served.headers(), timeout=600) as http:
        with path.open("rb") as f:
            r = http.post("/api/clouds", files={"file": ("cloud.ply", f)})
        if r.status_code != 201:
            raise StalkbotError(f"POST /api/clouds: {r.status_code} {r.text}")
        cloud_id = r.json()["id"]
        page.locator("button[data-tab=view]").click()
        page.frame_locator("#viewer").locator("canvas").first.wait_for(timeout=60_000)
        view = page.locator("#viewer").element_handle().content_frame()
        view.evaluate(DRAWN_JS)
        t0 = time.perf_counter()
        r = http.post("/api/viewer/show", json={"cloud_id": cloud_id})
        shown_s = time.perf_counter() - t0
        if r.status_code != 200:
            raise StalkbotError(f"POST /api/viewer/show: {r.status_code} {r.text}")
    drawn = r.json()["points_shown"]
    view.wait_for_function(f"() => window.__drawn >= {drawn}", timeout=300_000, polling=100)
    return {
        "points": points,
        "shown_points": drawn,
        "show_s": shown_s,
        "drawn_s": time.perf_counter() - t0,
        "isolated": page.evaluate("() => document.querySelector('#view-note').textContent === ''"),
    }


def _centre(page: Any, selector: str) -> tuple[float, float]:
    """The middle of the element ``selector`` on the page, where a click lands on it (checked):
    a mouse click there is an operator's, without Playwright's checks before a click (two
    animation frames of the element standing still, among others) in the time."""
    box = page.locator(selector).bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    if not page.evaluate(
        "([x, y, s]) => document.elementFromPoint(x, y) === document.querySelector(s)",
        [x, y, selector],
    ):
        raise StalkbotError(f"{selector} is covered on the page: a click there misses it")
    return x, y


def _estops(served: Any, page: Any, tries: int, timeout_s: float = 30.0) -> dict[str, Any]:
    """Click the console's E-STOP ``tries`` times, each timed to the server latched (polled),
    then reset."""
    from server.bench.serving import percentile

    latencies = []
    x, y = _centre(page, "[data-testid=estop]")
    with httpx.Client(base_url=served.url, headers=served.headers(), timeout=timeout_s) as http:
        for _ in range(tries):
            t0 = time.perf_counter()
            page.mouse.click(x, y)
            while http.get("/api/robot/state").json()["state"] != "estopped":
                if time.perf_counter() - t0 > timeout_s:
                    raise StalkbotError(f"the e-stop did not latch within {timeout_s:g} s")
                time.sleep(0.002)
            latencies.append(time.perf_counter() - t0)
            r = http.post("/api/robot/reset")
            if r.status_code != 200:
                raise StalkbotError(f"POST /api/robot/reset: {r.status_code} {r.text}")
            time.sleep(0.5)  # the next try not straight on the last one's reset
    return {
        "p50": percentile(latencies, 0.50),
        "p99": percentile(latencies, 0.99),
        "max": max(latencies),
        "all": latencies,
    }
