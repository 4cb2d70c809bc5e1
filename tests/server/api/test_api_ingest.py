"""``POST /api/datasets/ingest``: the real Luminar bag uploaded, ingested as a job, stored as a
dataset with its frames' clouds, and pipeline B run on it through the API; bad uploads."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from api_support import Api

LUMINAR_POINTS = [35707, 36055, 36267, 36457, 36336]


@pytest.fixture(scope="module")
def luminar(shared_data: Path) -> Path:
    return shared_data / "rosbag_luminar" / "test.bag"


def post_ingest(
    api: Api, path: Path, name: str | None = None, role: str = "operator", **form: Any
) -> Any:
    with path.open("rb") as f:
        files = {"file": (name or path.name, f, "application/octet-stream")}
        return api.client.post(
            "/api/datasets/ingest", files=files, data=form, headers=api.auth(role)
        )


def folders(api: Api) -> set[str]:
    root = api.settings.data / "datasets"
    return {p.name for p in root.iterdir()} if root.is_dir() else set()


def recordings(api: Api) -> set[str]:
    root = api.settings.data / "recordings"
    return {p.name for p in root.iterdir()} if root.is_dir() else set()


def test_the_luminar_bag_becomes_a_dataset_pipeline_b_runs_on(api: Api, luminar: Path) -> None:
    r = post_ingest(api, luminar)
    assert r.status_code == 202, r.text
    job = api.wait(r.json()["id"])
    assert job["status"] == "done" and job["kind"] == "ingest", job
    result = job["result"]
    assert result["frames"] == 5 and result["points"] == sum(LUMINAR_POINTS)
    assert result["warning_count"] == 1 and "another clock" in result["warnings"][0]
    ds = api.ok("GET", f"/api/datasets/{result['dataset_id']}", "viewer")
    assert (ds["kind"], ds["profile"], ds["seed"], ds["frames"]) == ("ingest", "recorded", None, 5)
    assert ds["name"] == "ingest test.bag" and not ds["has_truth"] and ds["truth"] is None
    points = [api.ok("GET", f"/api/clouds/{f['cloud_id']}", "viewer")["points"]
              for f in ds["frame_list"]]  # fmt: skip
    assert points == LUMINAR_POINTS
    params = api.ok("GET", f"/api/jobs/{job['id']}", "viewer")
    assert params["kind"] == "ingest"
    assert any(name.endswith(".bag") for name in recordings(api))  # the raw record is kept

    # A road 200 m wide is not a stalk row: pipeline B says to crop it...
    body = {"dataset_id": result["dataset_id"], "pipeline": "stalks"}
    run = api.wait(api.ok("POST", "/api/runs", json=body)["id"])
    assert run["status"] == "failed" and "crop it to the region of interest" in run["error"]
    # ... which the ingest does: the 30 m around the lidar, and the run completes.
    r = post_ingest(api, luminar, max_range_m="30", odometry_topic="none")
    job = api.wait(r.json()["id"])
    assert job["status"] == "done" and job["result"]["warning_count"] == 0, job
    assert job["result"]["points"] < sum(LUMINAR_POINTS)
    body = {"dataset_id": job["result"]["dataset_id"], "pipeline": "stalks"}
    run_id = api.ok("POST", "/api/runs", json=body)["id"]
    assert api.wait(run_id)["status"] == "done"
    run = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    assert run["result"]["pipeline"] == "stalks" and "stitch" in run["timings_s"]
    stitched = api.ok("GET", f"/api/clouds/{run['cloud_id']}", "viewer")
    assert stitched["points"] == job["result"]["points"]


def test_a_corrupt_upload_fails_its_job_and_leaves_nothing(
    api: Api, luminar: Path, tmp_path: Path
) -> None:
    cut = tmp_path / "cut.bag"
    cut.write_bytes(luminar.read_bytes()[:200_000])
    before = (api.ok("GET", "/api/datasets", "viewer")["total"], folders(api), recordings(api))
    r = post_ingest(api, cut, name="field day 3.bag")
    assert r.status_code == 202, r.text
    job = api.wait(r.json()["id"])
    assert job["status"] == "failed" and job["result"] is None
    assert job["error"].startswith("field day 3.bag: not readable as a ROS 1 bag")
    assert "\n" not in job["error"] and "recordings" not in job["error"]
    missing = api.wait(post_ingest(api, luminar, cloud_topic="/nope").json()["id"])
    assert missing["status"] == "failed" and "no topic /nope; the bag has:" in missing["error"]
    after = (api.ok("GET", "/api/datasets", "viewer")["total"], folders(api), recordings(api))
    assert after == before  # no dataset row, no folder, and the recordings are not kept


def test_uploads_that_are_refused_at_once(api: Api, luminar: Path, tmp_path: Path) -> None:
    ply = tmp_path / "cloud.ply"
    ply.write_text("ply\n")
    r = post_ingest(api, ply)
    assert r.status_code == 415 and "ends in .bag or .mcap" in r.json()["detail"]
    r = post_ingest(api, luminar, tolerance_s="0")
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "tolerance_s"] and "greater than 0" in error["msg"]
    r = post_ingest(api, luminar, role="labeller")
    assert r.status_code == 403
