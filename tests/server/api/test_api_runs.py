"""Detection runs through the API: pipeline A on an uploaded cloud to ``done`` with its result
JSON; bad requests (unknown pipeline, parameters out of the model's bounds, NaN coordinates,
unknown cloud, malformed JSON) refused with a 4xx that says what was wrong and nothing queued;
a twin dataset generated as a job, then a run on it; cancelling a running job."""

from __future__ import annotations

import time
from typing import Any

import pytest
from api_support import CYLINDER_FAST, Api

from pipeline.results import DetectionResult


def test_a_cylinder_run_ends_done_with_the_result_json(
    api: Api, cylinder_run: dict[str, Any]
) -> None:
    run = cylinder_run
    assert run["status"] == "done" and run["progress"] == 1.0 and run["error"] is None
    result = DetectionResult.model_validate(run["result"])
    assert result.pipeline == "cylinder" and result.target == 0
    stalk = result.stalks[0]
    assert stalk.radius is not None and abs(stalk.radius - 0.012) < 0.001
    assert {"load", "ransac"} <= set(result.timings_s)
    assert run["timings_s"] == result.timings_s
    assert run["params"]["repeats"] == CYLINDER_FAST["repeats"]
    job = api.ok("GET", f"/api/jobs/{run['id']}", "viewer")
    assert job["kind"] == "run" and job["status"] == "done"
    assert job["started_at"] is not None and job["finished_at"] is not None
    listed = api.ok("GET", "/api/runs", "viewer", params={"cloud_id": run["cloud_id"]})
    assert [r["id"] for r in listed["items"]] == [run["id"]] and listed["total"] == 1


@pytest.mark.parametrize(
    ("change", "status", "words"),
    [
        ({"pipeline": "cylindre"}, 422, "pipeline"),
        ({"params": {"repeats": 0}}, 422, "repeats"),
        ({"params": {"radius_min_m": -1}}, 422, "radius_min_m"),
        ({"params": {"no_such_parameter": 1}}, 422, "no_such_parameter"),
        ({"preset": "nonesuch"}, 422, "nonesuch"),
        ({"up": [float("nan"), 0, 1]}, 422, "up"),
        ({"up": [0, "x", 1]}, 422, "up"),
        ({"cloud_id": 999_999}, 404, "cloud 999999 does not exist"),
        ({"dataset_id": 999_999, "cloud_id": None}, 404, "dataset 999999 does not exist"),
        ({"dataset_id": 1}, 422, "exactly one of cloud_id and dataset_id"),
        ({"cloud_id": None}, 422, "exactly one of cloud_id and dataset_id"),
    ],
)
def test_bad_run_requests_are_refused_with_a_reason(
    api: Api, cylinder_run: dict[str, Any], change: dict[str, Any], status: int, words: str
) -> None:
    before = api.ok("GET", "/api/jobs", "viewer")["total"]
    body = {"cloud_id": cylinder_run["cloud_id"], "pipeline": "cylinder", **change}
    r = api.send_json("POST", "/api/runs", body)  # NaN as the bare word json.dumps writes
    assert r.status_code == status, r.text
    assert words in r.text, r.text
    assert api.ok("GET", "/api/jobs", "viewer")["total"] == before


def test_malformed_json_and_wrong_types_are_422(api: Api) -> None:
    headers = {**api.auth(), "Content-Type": "application/json"}
    r = api.client.post("/api/runs", content=b'{"pipeline": "cylinder", ', headers=headers)
    assert r.status_code == 422 and "json" in r.text.lower(), r.text
    r = api.client.post("/api/runs", json={"pipeline": "cylinder", "cloud_id": "one"})
    assert r.status_code == 401  # no token: the token is checked with the body
    r = api.client.post(
        "/api/runs", json={"pipeline": "cylinder", "cloud_id": "one"}, headers=api.auth()
    )
    assert r.status_code == 422 and "cloud_id" in r.text, r.text
    assert api.client.get("/api/health").status_code == 200


def test_pipeline_params_schema_and_defaults(api: Api) -> None:
    names = [p["name"] for p in api.ok("GET", "/api/pipelines", "viewer")]
    assert names == ["cylinder", "stalks", "grasp"]
    for name in names:
        info = api.ok("GET", f"/api/pipelines/{name}/params", "viewer")
        assert info["default_set"] in info["sets"]
        assert info["defaults"] == info["sets"][info["default_set"]]
        assert set(info["defaults"]) <= set(info["json_schema"]["properties"])
    cyl = api.ok("GET", "/api/pipelines/cylinder/params", "viewer")
    assert cyl["sets"]["thesis"]["max_iterations"] == 10_000
    r = api.client.get("/api/pipelines/nonesuch/params", headers=api.auth("viewer"))
    assert r.status_code == 422


def test_a_twin_dataset_job_then_a_run_on_it(api: Api) -> None:
    started = api.client.post(
        "/api/datasets/twin",
        json={"profile": "duo3d", "seed": 4, "frames": 1, "scale": 0.3},
        headers=api.auth(),
    )
    assert started.status_code == 202, started.text
    assert started.json()["status"] == "queued"
    job = api.wait(started.json()["id"])
    assert job["status"] == "done" and job["kind"] == "twin", job
    dataset_id = job["result"]["dataset_id"]
    ds = api.ok("GET", f"/api/datasets/{dataset_id}", "viewer")
    assert ds["profile"] == "duo3d" and ds["seed"] == 4 and ds["frames"] == 1
    assert ds["has_truth"] and ds["truth"]["stalks"]
    (frame,) = ds["frame_list"]
    cloud = api.ok("GET", f"/api/clouds/{frame['cloud_id']}", "viewer")
    assert cloud["dataset_id"] == dataset_id and cloud["points"] > 1000
    assert len(frame["pose"]) == 4
    listed = api.ok("GET", "/api/clouds", "viewer", params={"dataset_id": dataset_id})
    assert [c["id"] for c in listed["items"]] == [frame["cloud_id"]]

    body = {"dataset_id": dataset_id, "pipeline": "cylinder", "params": CYLINDER_FAST}
    run_id = api.ok("POST", "/api/runs", json=body)["id"]
    assert api.wait(run_id)["status"] == "done"
    run = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    assert run["dataset_id"] == dataset_id and run["cloud_id"] == frame["cloud_id"]
    assert run["result"]["pipeline"] == "cylinder"

    r = api.client.post("/api/datasets/twin", json={"profile": "nonesuch"}, headers=api.auth())
    assert r.status_code == 422 and "nonesuch" in r.text
    r = api.client.post("/api/datasets/twin", json={"frames": 0}, headers=api.auth())
    assert r.status_code == 422 and "frames" in r.text


def test_cancel_a_running_job(api: Api) -> None:
    # A twin big enough to take a while: the cancel lands while it renders.
    body = {"profile": "flash", "seed": 1, "frames": 20, "scale": 1.0}
    job_id = api.ok("POST", "/api/datasets/twin", json=body)["id"]
    deadline = time.monotonic() + 60
    while api.ok("GET", f"/api/jobs/{job_id}", "viewer")["status"] != "running":
        assert time.monotonic() < deadline, "the twin job never started"
        time.sleep(0.05)
    r = api.client.post(f"/api/jobs/{job_id}/cancel", headers=api.auth("viewer"))
    assert r.status_code == 403
    t0 = time.monotonic()
    r = api.client.post(f"/api/jobs/{job_id}/cancel", headers=api.auth())
    assert r.status_code == 202, r.text
    job = api.wait(job_id, timeout_s=60)
    print(f"cancelled after {time.monotonic() - t0:.2f} s")
    assert job["status"] == "cancelled" and job["error"] == "cancelled", job
    assert job["result"] is None
    r = api.client.post(f"/api/jobs/{job_id}/cancel", headers=api.auth())
    assert r.status_code == 409 and "already cancelled" in r.json()["detail"]
    r = api.client.post("/api/jobs/999999/cancel", headers=api.auth())
    assert r.status_code == 404
    # the worker is free again
    api.ok("GET", "/api/datasets", "viewer")
