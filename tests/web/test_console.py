"""The operator console end to end in headless Chromium (Debian's, driven by Playwright) against
a real ``stalkbot serve``: log in (a wrong token first), generate a twin, run pipeline B and see
the detections, accept one as a label; stand the robot in a field, move, capture, run pipeline
C and measure a grasp point, and see the reading; e-stop and reset; a page closed during a
motion stops it (no more heartbeats). Each step is screenshotted into a temporary folder."""

from __future__ import annotations

import json
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from mcap_support import read_back
from playwright.sync_api import sync_playwright

from server.bench.console import CHROMIUM, CHROMIUM_ARGS
from server.bench.serving import Served, serve

pytestmark = pytest.mark.slow

JOB_S = 180_000  # ms: the longest a job of these tests may take


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with pytest.MonkeyPatch.context() as env:
        # Chromium renders WebGL in software here: 2 M points take seconds a frame
        env.setenv("STALKBOT_VIEWER_MAX_POINTS", "100000")
        with serve(tmp_path_factory.mktemp("console") / "data") as s:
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
def page(browser: Any) -> Iterator[Any]:
    """A page in its own context, closed after the test whatever happens: a page a failed test
    left open keeps sending heartbeats for the next test's motion."""
    context = browser.new_context()
    p = context.new_page()
    yield p
    context.close()


class Shots:
    """Numbered screenshots of each step."""

    def __init__(self, page: Any, folder: Path) -> None:
        self.page, self.folder, self.n = page, folder, 0

    def __call__(self, step: str) -> None:
        self.n += 1
        self.page.screenshot(path=str(self.folder / f"{self.n:02d}-{step}.png"), full_page=True)


def _api(served: Served, path: str) -> Any:
    r = httpx.get(served.url + path, headers=served.headers(), timeout=10)
    r.raise_for_status()
    return r.json()


def _login(page: Any, served: Served) -> None:
    page.goto(served.url + "/")
    page.get_by_test_id("login-token").fill("not-a-token")
    page.get_by_test_id("login-submit").click()
    page.locator("#login-error").get_by_text("not known").wait_for()
    page.get_by_test_id("login-token").fill(str(served.token))
    page.get_by_test_id("login-submit").click()
    page.locator("#user").get_by_text("operator").wait_for()


def _generate(page: Any, profile: str, frames: int, scale: float, row: str = "") -> None:
    page.locator("button[data-tab=datasets]").click()
    form = page.locator("#twin-form")
    form.locator("select[name=profile]").select_option(profile)
    form.locator("input[name=frames]").fill(str(frames))
    form.locator("input[name=scale]").fill(str(scale))
    form.locator("input[name=row_length_m]").fill(row)
    before = page.locator("#twin-status").text_content()
    page.get_by_test_id("dataset-generate").click()
    page.wait_for_function(
        "(before) => { const t = document.querySelector('#twin-status').textContent;"
        " return t !== before && /ready|failed/.test(t); }",
        arg=before,
        timeout=JOB_S,
    )
    assert "ready" in (page.locator("#twin-status").text_content() or "")


def _run(page: Any, dataset_id: int, pipeline: str) -> int:
    page.locator("button[data-tab=run]").click()
    page.locator("#run-dataset").select_option(str(dataset_id))
    page.locator("#run-pipeline").select_option(pipeline)
    page.get_by_test_id("run-start").click()
    status = page.get_by_test_id("run-status")
    page.wait_for_function(
        "() => ['done', 'failed', 'cancelled'].includes("
        "document.querySelector('[data-testid=run-status]').textContent)",
        timeout=JOB_S,
    )
    assert status.text_content() == "done", page.locator("#run-error").text_content()
    return int(page.get_by_test_id("detections-count").text_content() or "0")


def _robot_job_done(page: Any, what: str) -> None:
    """Wait for the robot panel's job line to show ``what`` ended; it must have succeeded."""
    deadline = time.monotonic() + JOB_S / 1000
    while True:
        job = page.locator("#robot-job").text_content() or ""
        error = page.locator("#robot-error").text_content() or ""
        if error or any(job.startswith(f"{what}: {end}") for end in ("done", "failed", "cancel")):
            break
        assert time.monotonic() < deadline, (job, error)
        time.sleep(0.1)
    assert job.startswith(f"{what}: done") and not error, (job, error)


def _label_edits(page: Any, served: Served, label: dict[str, Any]) -> None:
    """Reject a label, undo, delete it, undo: each change is stored at once."""
    page.locator("button[data-tab=labels]").click()
    page.locator("#label-cloud").select_option(str(label["cloud_id"]))
    rows = page.locator("#label-table tbody tr")
    rows.first.get_by_text("accepted").wait_for()
    page.get_by_test_id("label-save").click()  # nothing picked yet
    page.locator("#label-error").get_by_text("pick the base").wait_for()

    def status() -> list[str]:
        page_ = _api(served, f"/api/labels?cloud_id={label['cloud_id']}")
        return [x["status"] for x in page_["items"]]

    def settle(want: list[str]) -> None:
        deadline = time.monotonic() + 10
        while (got := status()) != want:
            assert time.monotonic() < deadline, (got, want)
            time.sleep(0.05)

    rows.first.get_by_role("button", name="Reject").click()
    settle(["rejected"])
    page.locator("#label-undo").click()
    settle(["accepted"])
    rows.first.get_by_role("button", name="Delete").click()
    settle([])
    page.locator("#label-undo").click()
    settle(["accepted"])
    page.locator("#label-clouds-done").get_by_text("1 of").wait_for()


def test_the_operator_loop(served: Served, page: Any, tmp_path: Path) -> None:
    shot = Shots(page, tmp_path)
    _login(page, served)
    shot("logged-in")

    _generate(page, "flash", 5, 0.25)
    shot("twin")
    flash = _api(served, "/api/datasets")["items"][0]
    detections = _run(page, flash["id"], "stalks")
    assert detections > 0
    shot("pipeline-b")
    page.locator("button[data-tab=view]").click()
    page.locator("#view-shown").get_by_text("points").wait_for()
    page.frame_locator("#viewer").locator("canvas").first.wait_for(timeout=30_000)
    shot("3-d-view")
    page.locator("button[data-tab=run]").click()
    page.get_by_test_id("detection-accept").first.click()
    # the cell's text once the label is stored (a bare "label" also matches the buttons)
    page.locator("#detection-table").get_by_text(re.compile(r"label \d+ \(accepted\)")).wait_for()
    labels = _api(served, "/api/labels")["items"]
    assert len(labels) == 1 and labels[0]["status"] == "accepted"
    _label_edits(page, served, labels[0])
    shot("labels")

    _generate(page, "s7", 1, 0.1, "3")
    field = _api(served, "/api/datasets")["items"][0]
    page.locator("button[data-tab=robot]").click()
    page.locator("#field-dataset").select_option(str(field["id"]))
    page.locator("#move-x").fill("0.6")
    page.locator("#field-set").click()
    page.locator("#robot-kv").get_by_text(str(field["id"]), exact=True).wait_for()
    page.locator("#move-x").fill("1.0")
    page.get_by_test_id("move").click()
    _robot_job_done(page, "move")
    page.get_by_test_id("capture").click()
    _robot_job_done(page, "capture")
    shot("captured")
    capture = _api(served, "/api/datasets")["items"][0]
    assert capture["kind"] == "capture"
    assert _run(page, capture["id"], "grasp") > 0
    # Each grasp point shows the confidence pipeline C's check gave it (to two decimals).
    latest = _api(served, "/api/runs")["items"][0]["id"]
    result = _api(served, f"/api/runs/{latest}")["result"]
    given = [g["confidence"] for g in result["grasp_points"]]
    shown = page.get_by_test_id("grasp-confidence").all_text_contents()
    assert result["pipeline"] == "grasp" and given and None not in given, result
    assert len(shown) == len(given), (shown, given)
    pairs = list(zip(shown, given, strict=True))
    assert all(abs(float(s) - g) < 0.0051 for s, g in pairs), pairs
    with page.expect_download() as got:  # the run for Foxglove, through the page's token
        page.get_by_test_id("run-mcap").click()
    got.value.save_as(tmp_path / "run.mcap")
    topics = {topic for topic, *_ in read_back(tmp_path / "run.mcap").messages}
    assert {"/tf", "/stalkbot/cloud", "/stalkbot/grasp_points"} <= topics
    page.locator("button[data-tab=robot]").click()
    page.get_by_test_id("measure").click()
    _robot_job_done(page, "measure")
    latest = page.get_by_test_id("reading-latest")
    assert latest.text_content().startswith("reading "), latest.text_content()
    page.locator("#live-force polyline").wait_for(state="attached")  # drawn as it came
    shot("measured")
    assert _api(served, "/api/readings")["total"] == 1
    page.locator("#trace polyline").wait_for(state="attached")  # the measured trace, drawn
    page.locator("button[data-tab=readings]").click()
    page.locator("#reading-table tbody tr").first.click()
    page.locator("#trace-title").get_by_text(re.compile(r"^reading \d+$")).wait_for()
    page.locator("#tost").get_by_text("needs stalks with both").wait_for()  # one reading only
    page.locator("#review-run").select_option(
        str(_api(served, "/api/runs?pipeline=stalks")["items"][0]["id"])
    )
    page.locator("#review-go").click()
    page.locator("#review-kv").get_by_text("precision").wait_for()
    shot("readings")
    with page.expect_download() as got:  # the reading for a breeding database
        page.get_by_test_id("readings-brapi").click()
    brapi = json.loads(Path(got.value.path()).read_text())
    (observation,) = [
        o for o in brapi["observations"]["result"]["data"] if o["value"] and "force" in
        o["observationDbId"]
    ]  # fmt: skip
    assert observation["collector"] == _api(served, "/api/me")["name"]

    page.get_by_test_id("estop").click()
    page.wait_for_function(
        "() => document.querySelector('[data-testid=robot-state]').textContent"
        ".startsWith('estopped')"
    )
    shot("estopped")
    page.get_by_test_id("estop-reset").click()
    page.wait_for_function(
        "() => document.querySelector('[data-testid=robot-state]').textContent"
        ".startsWith('inactive')"
    )
    shot("reset")
    page.locator("button[data-tab=robot]").click()
    page.locator("#jog-joint").select_option("0")
    page.locator("button.jog[data-delta='0.01']").click()
    _robot_job_done(page, "jog")


def test_a_closed_page_stops_the_motion(served: Served, page: Any) -> None:
    _login(page, served)
    page.locator("button[data-tab=robot]").click()
    x0 = float(_api(served, "/api/robot/state")["x_m"])
    target = 2.9 if x0 < 1.5 else 0.1  # a drive of 1.4 m or more: 2.8 s at 0.5 m/s
    page.locator("#move-x").fill(f"{target:.2f}")
    page.get_by_test_id("move").click()
    page.locator("#robot-state").get_by_text("drive to").wait_for()
    time.sleep(0.5)
    assert _api(served, "/api/robot/state")["busy"] is not None  # the page's heartbeats keep it
    page.close()
    deadline = time.monotonic() + 3.0
    while (state := _api(served, "/api/robot/state"))["state"] != "fault":
        assert time.monotonic() < deadline, state
        time.sleep(0.05)
    assert state["fault"] == "heartbeat_timeout", state
    assert state["busy"] is None or "drive" in state["busy"]
    assert abs(float(state["x_m"]) - x0) < abs(target - x0) - 0.2  # stopped on the way
    httpx.post(served.url + "/api/robot/reset", headers=served.headers(), timeout=10)


def test_a_value_out_of_range_is_refused_before_it_is_sent(served: Served, page: Any) -> None:
    _login(page, served)
    page.locator("button[data-tab=run]").click()
    field = page.locator("#param-fields input[type=number][max]").first  # pipeline B's
    field.wait_for(state="attached")
    page.locator("#run-form details").evaluate("d => d.open = true")
    name, top = field.get_attribute("name"), float(field.get_attribute("max") or 0)
    field.fill(str(top * 10 + 1))
    runs = _api(served, "/api/runs")["total"]
    page.get_by_test_id("run-start").click()
    assert field.evaluate("f => f.validationMessage"), name  # the browser says why
    time.sleep(0.5)
    assert _api(served, "/api/runs")["total"] == runs  # nothing was sent


def test_a_lost_server_is_said_and_the_console_comes_back(
    page: Any, tmp_path_factory: pytest.TempPathFactory
) -> None:
    data = tmp_path_factory.mktemp("lost") / "data"
    with serve(data) as first:
        _login(page, first)
        page.wait_for_function(
            "() => document.querySelector('[data-testid=robot-state]').textContent === 'inactive'"
        )
        port = first.url.rsplit(":", 1)[1]
    page.locator("#robot-state").get_by_text("no connection").wait_for()
    page.locator("button[data-tab=datasets]").click()
    page.get_by_test_id("dataset-generate").click()  # tried while the server is away
    page.locator("#banner").get_by_text("cannot be reached").wait_for()
    assert "retrying" in (page.locator("#banner").text_content() or "")
    assert page.get_by_test_id("robot-state").text_content() == "no connection"
    with serve(data, port=int(port)):
        page.wait_for_function(
            "() => document.querySelector('[data-testid=robot-state]').textContent === 'inactive'",
            timeout=30_000,
        )
        assert page.get_by_test_id("robot-state").text_content() == "inactive"
        page.locator("button[data-tab=readings]").click()  # its next request clears the banner
        page.wait_for_function("() => document.querySelector('#banner').hidden")
        assert page.locator("#banner").is_hidden()


def test_a_recording_is_ingested_from_the_datasets_tab(
    served: Served, page: Any, shared_data: Path
) -> None:
    _login(page, served)
    page.locator("button[data-tab=datasets]").click()
    form = page.get_by_test_id("ingest-form")
    form.locator("input[name=file]").set_input_files(
        str(shared_data / "rosbag_luminar" / "test.bag")
    )
    form.locator("input[name=max_range_m]").fill("30")
    form.locator("#ingest-start").click()
    status = page.locator("#ingest-status")
    status.get_by_text("5 frames").wait_for(timeout=JOB_S)
    dataset_id = int((status.text_content() or "").split(":")[0].split()[1])
    assert "another clock" in (status.text_content() or "")  # the job's warning is shown
    page.locator("#dataset-table").get_by_text("ingest test.bag").first.wait_for()
    ds = _api(served, f"/api/datasets/{dataset_id}")
    assert ds["kind"] == "ingest" and ds["frames"] == 5


def test_a_row_map_from_the_review_page(served: Served, page: Any, tmp_path: Path) -> None:
    twin = {"profile": "flash", "seed": 4, "frames": 3, "scale": 0.1}  # seconds, not minutes
    r = httpx.post(served.url + "/api/datasets/twin", json=twin, headers=served.headers())
    job_id = r.json()["id"]
    deadline = time.monotonic() + JOB_S / 1000
    while (job := _api(served, f"/api/jobs/{job_id}"))["status"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
    assert job["status"] == "done", job
    _login(page, served)
    page.locator("button[data-tab=readings]").click()
    page.locator("#rowmap-datasets").select_option([str(job["result"]["dataset_id"])])
    page.get_by_test_id("rowmap-go").click()
    page.locator("#rowmap-kv").get_by_text("stalks per metre").wait_for(timeout=JOB_S)
    plot = page.get_by_test_id("rowmap-plot")
    plot.wait_for()
    page.wait_for_function("() => document.querySelector('#rowmap-plot').naturalWidth > 600")
    assert (page.get_by_test_id("rowmap-status").text_content() or "").startswith("map ")
    with page.expect_download() as got:  # the table, through the page's token
        page.get_by_test_id("rowmap-csv").click()
    assert Path(got.value.path()).read_text().startswith("id,along_m,lateral_m,")
