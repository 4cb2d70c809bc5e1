"""The closed loop an operator runs in the field, through the API on the simulated robot: stand
in a twin field, drive along the row, capture the mast camera's sweep, run pipeline C on it,
measure a grasp point; the reading is stored with its stalk and plot, and its diameter is the
twin stalk's within 1 mm. Also what a capture refuses."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_support import Api, Heartbeat, open_api
from mcap_support import read_back

pytestmark = pytest.mark.slow

FIELD = {"profile": "s7", "seed": 5, "frames": 1, "scale": 0.1, "row_length_m": 3.0,
         "variant": "baseline"}  # fmt: skip
"""A 3 m row of the mast camera's profile; its one frame is rendered small: the robot needs
the field, not the pictures. Today's field without the hard cases: in a clump the simulated
gripper closes on two stalks at once and reads their joint width, which this test, checking a
reading's diameter against its stalk's, is not about."""


@pytest.fixture(scope="module")
def field_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, int]]:
    """An app of its own (the robot stands in a field) and the twin field's dataset id."""
    with open_api(tmp_path_factory.mktemp("loop")) as api:
        api.app.state.jobs.warm_up()
        job = api.wait(api.ok("POST", "/api/datasets/twin", json={**FIELD, "stereo": False})["id"])
        assert job["status"] == "done", job
        yield api, job["result"]["dataset_id"]


def _done(api: Api, started: dict[str, Any]) -> dict[str, Any]:
    job = api.wait(started["id"], timeout_s=300)
    assert job["status"] == "done", job
    return job


def _nearest_stalk(truth: dict[str, Any], p: np.ndarray) -> tuple[dict[str, Any], float]:
    """The truth stalk whose axis passes nearest to world point ``p``, and that distance."""
    best, best_d = truth["stalks"][0], np.inf
    for s in truth["stalks"]:
        b, t = np.asarray(s["base"]), np.asarray(s["top"])
        f = np.clip((p - b) @ (t - b) / ((t - b) @ (t - b)), 0.0, 1.0)
        d = float(np.linalg.norm(b + f * (t - b) - p))
        if d < best_d:
            best, best_d = s, d
    return best, best_d


def test_move_capture_detect_measure(field_api: tuple[Api, int], tmp_path: Path) -> None:
    api, field_id = field_api
    r = api.client.post("/api/robot/capture", json={}, headers=api.auth())
    assert r.status_code == 409 and "no field" in r.json()["detail"], r.text

    state = api.ok("POST", "/api/robot/field", json={"dataset_id": field_id, "x": 0.5})
    assert state["field_dataset_id"] == field_id and state["x_m"] == pytest.approx(0.5)
    plot = api.ok("POST", "/api/plots", json={"row": "R3", "plot": "P12", "accession": "PI 1"})

    with Heartbeat(api):
        _done(api, api.ok("POST", "/api/robot/move", json={"x": 1.1, "plot_id": plot["id"]}))
        assert api.ok("GET", "/api/robot/state", "viewer")["x_m"] == pytest.approx(1.1)
        capture = _done(api, api.ok("POST", "/api/robot/capture", json={"scale": 0.25}))
    dataset = api.ok("GET", f"/api/datasets/{capture['result']['dataset_id']}", "viewer")
    assert dataset["kind"] == "capture" and dataset["frames"] == len(dataset["frame_list"]) == 5
    first = np.asarray(dataset["frame_list"][0]["pose"])
    assert first[0, 3] == pytest.approx(1.125, abs=0.01)  # the camera 25 mm ahead, shaken
    state = api.ok("GET", "/api/robot/state", "viewer")
    assert state["x_m"] == pytest.approx(1.5, abs=0.01)  # at the last frame, 0.4 m on

    run = _done(
        api, api.ok("POST", "/api/runs", json={"dataset_id": dataset["id"], "pipeline": "grasp"})
    )
    run = api.ok("GET", f"/api/runs/{run['id']}", "viewer")
    points = run["result"]["grasp_points"]
    assert points, run["result"]
    pose = np.asarray(api.ok("GET", f"/api/clouds/{run['cloud_id']}", "viewer")["pose"])
    truth = dataset["truth"]

    with Heartbeat(api):
        job = _done(api, api.ok("POST", "/api/robot/measure", json={"run_id": run["id"],
                                                                   "grasp_index": 0}))  # fmt: skip
    reading = job["result"]
    world = pose[:3, :3] @ np.asarray(points[0]["position"]) + pose[:3, 3]
    stalk, off_m = _nearest_stalk(truth, world)
    assert off_m < 0.01, (off_m, points[0])
    assert reading["outcome"] == "measured", reading
    assert abs(reading["diameter_m"] - 2.0 * stalk["radius"]) < 0.001, (reading, stalk)

    stored = api.ok("GET", f"/api/readings/{reading['reading_id']}", "viewer")
    assert stored["source"] == "automated" and stored["plot_id"] == plot["id"]
    assert stored["force_n"] > 0 and stored["label_id"] is not None
    label = api.ok("GET", f"/api/labels/{stored['label_id']}", "viewer")
    assert label["status"] == "proposed" and label["cloud_id"] == run["cloud_id"]

    # The session as Foxglove reads it: the reading's force trace and the arm's joint states
    # during the routine, on one clock.
    answer = api.client.get(f"/api/runs/{run['id']}/mcap", headers=api.auth("viewer"))
    assert answer.status_code == 200
    (tmp_path / "session.mcap").write_bytes(answer.content)
    back = read_back(tmp_path / "session.mcap")
    joints = back.decoded("/stalkbot/joint_states")
    force = back.decoded("/stalkbot/force")
    assert len(joints) > 100 and len(force) == len(stored["force_trace_n"])
    assert [j["name"] for j in joints[0][1]["joints"]] == ["stage_z", "theta1", "theta2"]
    assert joints[0][0] < force[0][0] and force[-1][0] < joints[-1][0]


def test_capture_refuses_the_end_of_the_row(field_api: tuple[Api, int]) -> None:
    api, field_id = field_api
    api.ok("POST", "/api/robot/field", json={"dataset_id": field_id, "x": 2.9})
    r = api.client.post("/api/robot/capture", json={}, headers=api.auth())
    assert r.status_code == 409 and "move the robot to between" in r.json()["detail"], r.text
    r = api.client.post("/api/robot/field", json={"dataset_id": field_id, "x": 9.0},
                        headers=api.auth())  # fmt: skip
    assert r.status_code == 409 and "outside the field" in r.json()["detail"], r.text
    r = api.client.post("/api/robot/field", json={"dataset_id": 10**6}, headers=api.auth())
    assert r.status_code == 404, r.text
