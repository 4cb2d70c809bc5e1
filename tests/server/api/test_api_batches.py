"""``/api/batches``: a batch over stored twin datasets runs as a job with progress, stores and
scores each run, and a second batch with the same parameters skips them all; bad input is a
422 before anything is queued."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import CYLINDER_FAST, Api


def _twin(api: Api, seed: int) -> int:
    body = {"profile": "duo3d", "seed": seed, "frames": 1, "scale": 0.25, "stereo": False}
    job = api.wait(api.ok("POST", "/api/datasets/twin", json=body)["id"])
    assert job["status"] == "done", job
    return int(job["result"]["dataset_id"])


@pytest.mark.slow
def test_a_batch_runs_stores_scores_and_resumes(api: Api) -> None:
    ids = [_twin(api, 21), _twin(api, 22)]
    body: dict[str, Any] = {"dataset_ids": ids, "pipeline": "cylinder", "params": CYLINDER_FAST,
                            "workers": 1}  # fmt: skip
    started = api.ok("POST", "/api/batches", json=body)
    job = api.wait(started["id"])
    assert job["status"] == "done" and job["kind"] == "batch", job
    batch = api.ok("GET", f"/api/batches/{started['batch_id']}", "viewer")
    assert batch["status"] == "done" and batch["summary"]["done"] == 2
    assert [i["status"] for i in batch["items"]] == ["done", "done"]
    for item in batch["items"]:
        assert item["score"]["source"] == "truth"
        run = api.ok("GET", f"/api/runs/{item['run_id']}", "viewer")
        assert run["status"] == "done" and run["dataset_id"] == item["dataset_id"]
    again = api.ok("POST", "/api/batches", json=body)
    assert api.wait(again["id"])["status"] == "done"
    second = api.ok("GET", f"/api/batches/{again['batch_id']}", "viewer")
    assert second["summary"]["skipped"] == 2 and second["summary"]["done"] == 0
    assert [i["run_id"] for i in second["items"]] == [i["run_id"] for i in batch["items"]]
    listed = api.ok("GET", "/api/batches", "viewer")
    assert {again["batch_id"], started["batch_id"]} <= {b["id"] for b in listed["items"]}


def test_bad_batches_are_refused_before_anything_is_queued(api: Api) -> None:
    jobs_before = api.ok("GET", "/api/jobs", "viewer")["total"]
    for body, code, words in (
        ({"dataset_ids": [999_999], "pipeline": "cylinder"}, 404, "dataset 999999 does not exist"),
        ({"dataset_ids": [1], "pipeline": "cylinder", "params": {"repeats": 0}}, 422, "repeats"),
        ({"dataset_ids": [1], "pipeline": "cylinder", "address": "h:1"}, 422, "ray engine"),
    ):
        r = api.client.post("/api/batches", json=body, headers=api.auth())
        assert r.status_code == code and words in str(r.json()["detail"]), r.text
    r = api.client.post("/api/batches", json={"dataset_ids": [], "pipeline": "x"},
                        headers=api.auth())  # fmt: skip
    assert r.status_code == 422
    assert api.ok("GET", "/api/jobs", "viewer")["total"] == jobs_before
