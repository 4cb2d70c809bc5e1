"""Labels: create, read, list, change, review and delete; a detection accepted as a label; a
label on a deleted cloud (404); the labels CSV; a run reviewed against the accepted labels of
its cloud (precision, recall, F1 and the counts of thesis Tables 6.2/6.3)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from api_support import CYLINDER_FAST, Api, stalk_cloud, upload

from pipeline.cloud import PointCloud, write_cloud


def _small_cloud(api: Api, tmp_path: Path, name: str = "c.ply") -> int:
    xyz = np.random.default_rng(len(name)).uniform(-0.5, 0.5, (200, 3))
    r = upload(api, write_cloud(PointCloud(xyz), tmp_path / name))
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_label_crud(api: Api, tmp_path: Path) -> None:
    cloud_id = _small_cloud(api, tmp_path)
    body = {"cloud_id": cloud_id, "base": [0, 0, 0], "top": [0, 0, 1.5], "radius": 0.011}
    r = api.client.post("/api/labels", json=body, headers=api.auth("labeller"))
    assert r.status_code == 201, r.text
    label = r.json()
    assert label["status"] == "proposed" and label["author"].startswith("labeller")
    assert label["base"] == [0, 0, 0] and label["radius"] == 0.011
    assert api.ok("GET", f"/api/labels/{label['id']}", "viewer") == label
    listed = api.ok("GET", "/api/labels", "viewer", params={"cloud_id": cloud_id})
    assert listed["total"] == 1 and listed["items"][0]["id"] == label["id"]

    changed = api.ok(
        "PATCH",
        f"/api/labels/{label['id']}",
        "labeller",
        json={"top": [0.01, 0, 1.4], "radius": 0.012, "status": "accepted"},
    )
    assert changed["top"] == [0.01, 0, 1.4] and changed["base"] == [0, 0, 0]
    assert changed["radius"] == 0.012 and changed["status"] == "accepted"
    assert changed["updated_at"] >= label["updated_at"]
    accepted = api.ok(
        "GET", "/api/labels", "viewer", params={"cloud_id": cloud_id, "status": "accepted"}
    )
    assert accepted["total"] == 1
    rejected = api.ok(
        "GET", "/api/labels", "viewer", params={"cloud_id": cloud_id, "status": "rejected"}
    )
    assert rejected["total"] == 0

    for bad, code, words in (
        ({"base": [0, 0, 0], "top": [0, 0, 0]}, 422, "different points"),
        ({"radius": -0.01}, 422, "radius"),
        ({"radius": float("inf")}, 422, "radius"),
        ({"status": "maybe"}, 422, "status"),
        ({"base": [0, 0]}, 422, "base"),
        ({"plot_id": 999_999}, 404, "plot 999999 does not exist"),
    ):
        r = api.send_json("POST", "/api/labels", {**body, **bad}, "labeller")
        assert r.status_code == code and words in r.text, (bad, r.text)
    r = api.client.patch(
        f"/api/labels/{label['id']}", json={"top": [0, 0, 0]}, headers=api.auth("labeller")
    )
    assert r.status_code == 422 and "different points" in r.text

    r = api.client.delete(f"/api/labels/{label['id']}", headers=api.auth("labeller"))
    assert r.status_code == 204
    r = api.client.get(f"/api/labels/{label['id']}", headers=api.auth("viewer"))
    assert r.status_code == 404 and f"label {label['id']} does not exist" in r.text


def test_a_label_on_a_deleted_cloud_is_404(api: Api, tmp_path: Path) -> None:
    cloud_id = _small_cloud(api, tmp_path, "gone.ply")
    body = {"cloud_id": cloud_id, "base": [0, 0, 0], "top": [0, 0, 1], "radius": 0.01}
    kept = api.ok("POST", "/api/labels", "labeller", json=body)
    r = api.client.delete(f"/api/clouds/{cloud_id}", headers=api.auth("labeller"))
    assert r.status_code == 204
    r = api.client.post("/api/labels", json=body, headers=api.auth("labeller"))
    assert r.status_code == 404 and f"cloud {cloud_id} does not exist" in r.json()["detail"]
    assert api.client.get(f"/api/clouds/{cloud_id}", headers=api.auth()).status_code == 404
    ids = [c["id"] for c in api.ok("GET", "/api/clouds", "viewer", params={"limit": 1000})["items"]]
    assert cloud_id not in ids
    # its labels stay
    assert api.ok("GET", f"/api/labels/{kept['id']}", "viewer")["cloud_id"] == cloud_id


def test_labels_csv(api: Api, tmp_path: Path) -> None:
    cloud_id = _small_cloud(api, tmp_path, "csv.ply")
    body = {"cloud_id": cloud_id, "base": [0.1, 0.2, 0], "top": [0.1, 0.2, 1], "radius": 0.01}
    label = api.ok("POST", "/api/labels", "labeller", json=body)
    r = api.client.get("/api/labels/export.csv", headers=api.auth("viewer"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = {int(row["id"]): row for row in csv.DictReader(io.StringIO(r.text))}
    row = rows[label["id"]]
    assert int(row["cloud_id"]) == cloud_id and float(row["base_y_m"]) == 0.2
    assert float(row["radius_m"]) == 0.01 and row["status"] == "proposed"


def test_accept_a_detection_and_review_the_run(api: Api, tmp_path: Path) -> None:
    # A run of its own, so no other test's labels are on its cloud. The review takes the
    # vertical from the cloud's pose, or +z when it has none (an upload): a world-frame stalk.
    cloud_id = upload(api, stalk_cloud(tmp_path / "review.ply", world=True)).json()["id"]
    body = {"cloud_id": cloud_id, "pipeline": "cylinder", "params": CYLINDER_FAST}
    run_id = api.ok("POST", "/api/runs", json=body)["id"]
    r = api.client.get(f"/api/review/runs/{run_id}", headers=api.auth("viewer"))
    assert r.status_code in (404, 409)  # not finished (or not even started)
    assert api.wait(run_id)["status"] == "done"

    r = api.client.get(f"/api/review/runs/{run_id}", headers=api.auth("viewer"))
    assert r.status_code == 409 and "no accepted labels" in r.json()["detail"]

    r = api.client.post(f"/api/runs/{run_id}/detections/0/accept", headers=api.auth("labeller"))
    assert r.status_code == 201, r.text
    label = r.json()
    run = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    stalk = run["result"]["stalks"][0]
    assert label["status"] == "accepted" and label["cloud_id"] == cloud_id
    assert label["detection_id"] is not None
    np.testing.assert_allclose(label["base"], stalk["base"])
    assert label["radius"] == stalk["radius"]
    r = api.client.post(f"/api/runs/{run_id}/detections/7/accept", headers=api.auth("labeller"))
    assert r.status_code == 404 and "no stalk 7" in r.text
    # rejected: a reviewed false positive, a label the review leaves out of its truth
    r = api.client.post(f"/api/runs/{run_id}/detections/0/reject", headers=api.auth("labeller"))
    assert r.status_code == 201 and r.json()["status"] == "rejected", r.text
    assert api.ok("GET", f"/api/review/runs/{run_id}", "viewer")["labels"] == 1
    r = api.client.post("/api/runs/999999/detections/0/accept", headers=api.auth("labeller"))
    assert r.status_code == 404

    review = api.ok("GET", f"/api/review/runs/{run_id}", "viewer")
    assert review["run_id"] == run_id and review["cloud_id"] == cloud_id
    assert review["labels"] == 1 and review["detections"] == len(run["result"]["stalks"])
    s = review["stalks"]["scores"]
    assert s["tp"] == 1 and s["fn"] == 0 and s["fp"] == review["detections"] - 1
    # one true stalk found among the run's detections: P = 1 / detections, R = 1
    precision = 1 / review["detections"]
    assert s["recall"] == 1.0 and s["precision"] == pytest.approx(precision)
    assert s["f1"] == pytest.approx(2 * precision / (precision + 1))
    # a second, far-away accepted label is a stalk the run missed
    far = {"cloud_id": cloud_id, "base": [0.5, 0.9, -0.2], "top": [0.5, 0.9, 0.2], "radius": 0.01}
    api.ok("POST", "/api/labels", "labeller", json={**far, "status": "accepted"})
    review = api.ok("GET", f"/api/review/runs/{run_id}", "viewer")
    assert review["labels"] == 2 and review["stalks"]["scores"]["fn"] == 1
    assert review["stalks"]["scores"]["recall"] == 0.5
    r = api.client.get("/api/review/runs/999999", headers=api.auth("viewer"))
    assert r.status_code == 404
