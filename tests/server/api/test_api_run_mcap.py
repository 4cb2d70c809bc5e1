"""``GET /api/runs/{id}/mcap``: a run made through the API, downloaded as MCAP and read back with
the ``mcap`` reader (the uploaded cloud's points, the result's stalk, a label and its reading's
force trace at the time it was taken); a run on a twin dataset with one cloud per frame; 404
for an unknown run, 409 for one without a result; the temporary file gone once sent."""

from __future__ import annotations

import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_support import Api
from mcap_support import cloud_points, read_back
from sqlmodel import Session

from pipeline.cloud import read_cloud
from server.store.models import Job, JobStatus, Run

TAKEN = datetime(2026, 6, 1, 12, 0, tzinfo=UTC)


def download(api: Api, run_id: int, path: Path) -> Path:
    r = api.client.get(f"/api/runs/{run_id}/mcap", headers=api.auth("viewer"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert f'filename="run-{run_id}.mcap"' in r.headers["content-disposition"]
    path.write_bytes(r.content)
    return path


def _vec(d: dict[str, Any]) -> np.ndarray:
    return np.array([d.get(k, 0.0) for k in "xyz"])


def test_a_cloud_run_with_a_label_and_a_reading(
    api: Api, cylinder_run: dict[str, Any], stalk_ply: Path, tmp_path: Path
) -> None:
    run_id, cloud_id = cylinder_run["id"], cylinder_run["cloud_id"]
    stalk = cylinder_run["result"]["stalks"][0]
    label = api.ok("POST", "/api/labels", "labeller", json={
        "cloud_id": cloud_id, "base": stalk["base"], "top": stalk["top"], "radius": 0.012,
        "status": "accepted",
    })  # fmt: skip
    reading = api.ok("POST", "/api/readings", "labeller", json={
        "label_id": label["id"], "source": "automated", "force_n": 42.0,
        "force_trace_n": [0.0, 42.0, 3.0], "trace_t_s": [0.0, 0.2, 0.4],
        "taken_at": TAKEN.isoformat(),
    })  # fmt: skip
    before = set(Path(tempfile.gettempdir()).glob(f"stalkbot-run-{run_id}-*"))
    back = read_back(download(api, run_id, tmp_path / "run.mcap"))
    assert set(Path(tempfile.gettempdir()).glob(f"stalkbot-run-{run_id}-*")) == before

    topics = back.topics()
    for topic, schema in [
        ("/tf", "foxglove.FrameTransforms"), ("/stalkbot/cloud", "foxglove.PointCloud"),
        ("/stalkbot/detections", "foxglove.SceneUpdate"), ("/stalkbot/labels",
        "foxglove.SceneUpdate"), ("/stalkbot/force", "stalkbot.ForceSample"),
    ]:  # fmt: skip
        assert topics[topic][0] == schema, topic
    assert topics["/tf"][2] == topics["/stalkbot/cloud"][2] == 1
    ((_, msg),) = back.decoded("/stalkbot/cloud")
    assert msg["frame_id"] == "camera_0"
    points = cloud_points(msg)
    xyz = np.column_stack([points["x"], points["y"], points["z"]])
    np.testing.assert_allclose(xyz, read_cloud(stalk_ply).xyz, atol=2e-7)

    ((_, scene),) = back.decoded("/stalkbot/detections")
    (cyl,) = scene["entities"][0]["cylinders"]
    assert _vec(cyl["size"])[0] == pytest.approx(2 * stalk["radius"])
    centre = (np.array(stalk["base"]) + np.array(stalk["top"])) / 2
    np.testing.assert_allclose(_vec(cyl["pose"]["position"]), centre, atol=1e-9)
    ((_, labels),) = back.decoded("/stalkbot/labels")
    assert f"label-{label['id']}" in {e["id"] for e in labels["entities"]}
    ours = [(t, f) for t, f in back.decoded("/stalkbot/force") if f["reading_id"] == reading["id"]]
    t0 = round(TAKEN.timestamp() * 1e9)
    assert [(t - t0, f["force_n"]) for t, f in ours] == [
        (0, 0.0), (200_000_000, 42.0), (400_000_000, 3.0)
    ]  # fmt: skip


def test_a_run_on_a_twin_dataset_has_a_cloud_per_frame(api: Api, tmp_path: Path) -> None:
    body = {"profile": "s7", "seed": 3, "frames": 2, "scale": 0.1}
    job = api.wait(api.ok("POST", "/api/datasets/twin", json=body)["id"])
    assert job["status"] == "done", job
    dataset_id = job["result"]["dataset_id"]
    run = api.wait(api.ok("POST", "/api/runs", json={"dataset_id": dataset_id,
                                                     "pipeline": "grasp"})["id"])  # fmt: skip
    assert run["status"] == "done", run
    back = read_back(download(api, run["id"], tmp_path / "twin.mcap"))
    frames = [m["frame_id"] for _, m in back.decoded("/stalkbot/cloud")]
    assert frames == ["camera_0", "camera_1"]
    ds = api.ok("GET", f"/api/datasets/{dataset_id}", "viewer")
    for (_, tf), frame in zip(back.decoded("/tf"), ds["frame_list"], strict=True):
        np.testing.assert_allclose(
            _vec(tf["transforms"][0]["translation"]), np.asarray(frame["pose"])[:3, 3], atol=1e-9
        )
    ((_, grasps),) = back.decoded("/stalkbot/grasp_points")
    assert len(grasps.get("entities", [])) == len(run["result"]["grasp_points"]) > 0
    assert {e["frame_id"] for e in grasps.get("entities", [])} <= {"camera_0"}


def test_unknown_and_unfinished_runs(api: Api) -> None:
    r = api.client.get("/api/runs/999999/mcap", headers=api.auth("viewer"))
    assert r.status_code == 404 and "run 999999 does not exist" in r.text
    with Session(api.app.state.engine) as s:
        job = Job(kind="run", status=JobStatus.failed, error="for the test")
        s.add(job)
        s.flush()
        s.add(Run(id=job.id, pipeline="cylinder"))
        s.commit()
        run_id = job.id
    r = api.client.get(f"/api/runs/{run_id}/mcap", headers=api.auth("viewer"))
    assert r.status_code == 409 and "has no result to export (its job is failed)" in r.text
