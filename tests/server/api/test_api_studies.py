"""``/api/studies``: a tuning study as a job on the store's labelled clouds (twin clouds with
labels from their truth), its trials and held-out scores, its best set taken by a run; the
refusals (no labelled clouds, a bad field, too many trials, a metric of another pipeline); and
Optuna's tables kept out of the store's own schema (they would clash with its migrations)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from api_support import Api, open_api
from sqlalchemy import inspect

from server.services.tuning.data import add_twin_clouds
from server.services.tuning.study import study_storage


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """An app of the module's own, its worker started at once."""
    with open_api(tmp_path_factory.mktemp("studies")) as api:
        api.app.state.jobs.warm_up()
        yield api


def test_a_study_needs_labelled_clouds_and_settings_the_model_takes(tuned: Api) -> None:
    r = tuned.client.post("/api/studies", json={"pipeline": "stalks"}, headers=tuned.auth())
    assert r.status_code == 409 and "accepted labels" in r.json()["detail"], r.text
    for body, why in (
        ({"pipeline": "stalks", "trials": 501}, "trials"),
        ({"pipeline": "stalks", "fields": ["slices.nope"]}, "nope"),
        ({"pipeline": "stalks", "metric": "grasp_precision"}, "does not score"),
        ({"pipeline": "stalks", "params": {"cone_angle_rad": 2.0}}, "cone_angle_rad"),
        ({"pipeline": "stalks", "preset": "nonesuch"}, "nonesuch"),
    ):
        r = tuned.client.post("/api/studies", json=body, headers=tuned.auth())
        assert r.status_code == 422 and why in r.text, (body, r.text)
    r = tuned.client.post(
        "/api/studies", json={"pipeline": "stalks"}, headers=tuned.auth("labeller")
    )
    assert r.status_code == 403
    assert tuned.client.get("/api/studies/1", headers=tuned.auth("viewer")).status_code == 404


@pytest.mark.slow
def test_a_study_runs_as_a_job_and_its_best_set_runs(tuned: Api, tmp_path: Path) -> None:
    ids = add_twin_clouds(tuned.app.state.engine, tuned.settings.data, tmp_path / "twin",
                          [300, 301], frames=3, scale=0.25)  # fmt: skip
    body = {"pipeline": "stalks", "preset": "published", "trials": 2, "seed": 1,
            "fields": ["slices.noise_factor", "min_inliers"], "cloud_ids": ids}  # fmt: skip
    started = tuned.ok("POST", "/api/studies", json=body)
    job = tuned.wait(started["id"], timeout_s=300)
    assert job["status"] == "done", job
    assert job["kind"] == "tune"

    listed = tuned.ok("GET", "/api/studies", "viewer")
    assert [s["id"] for s in listed["items"]] == [started["id"]]
    study = tuned.ok("GET", f"/api/studies/{started['id']}", "viewer")
    assert study["status"] == "done" and study["pipeline"] == "stalks"
    assert set(study["held_out_before"]) == {"published", "default"}
    held = set(study["held_out_cloud_ids"])
    assert len(held) == 1 and held | set(study["train_cloud_ids"]) == set(ids)
    done = [t for t in study["trial_log"] if t["state"] == "complete"]
    assert len(done) == 2 and all(not held & set(t["cloud_ids"]) for t in study["trial_log"])
    assert [d["path"] for d in study["space"]] == ["slices.noise_factor", "min_inliers"]

    # The study is in Optuna's storage beside the store, not among the store's tables.
    stored = optuna.load_study(
        study_name=study["study_name"], storage=study_storage(tuned.settings.database())
    )
    assert len(stored.trials) == len(study["trial_log"])
    tables = set(inspect(tuned.app.state.engine).get_table_names())
    assert not {"studies", "trials", "version_info"} & tables

    best = tuned.ok("GET", f"/api/studies/{started['id']}/best", "viewer")
    assert best["pipeline"] == "stalks" and best["score"] == study["best"]["score"]
    run_body = {"cloud_id": sorted(held)[0], "pipeline": "stalks", "params": best["params"]}
    run = tuned.ok("POST", "/api/runs", json=run_body)
    assert tuned.wait(run["id"])["status"] == "done"
    params = tuned.ok("GET", f"/api/runs/{run['id']}", "viewer")["params"]
    assert params["slices"]["noise_factor"] == best["params"]["slices"]["noise_factor"]
    # The held-out score after tuning is what that run scores against the held-out cloud's
    # labels in the run review (F1, the study's default metric), computed apart from the study.
    review = tuned.ok("GET", f"/api/review/runs/{run['id']}", "viewer")
    assert review["stalks"]["scores"]["tp"] > 0  # a score of 0 both ways would say little
    assert study["held_out_after"] == pytest.approx(review["stalks"]["scores"]["f1"], abs=1e-12)
