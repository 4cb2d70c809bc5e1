"""A request is read as its schema is written (server/api/schemas.py's Integer, Id, Finite,
StrictJson): a body's number is a JSON number and its integer JSON Schema's (``3`` or ``3.0``),
never ``true``, ``"3"`` or a text where a date is due, a pipeline's parameters too; and a
literal path beside an id's (``/api/labels/export.csv``) answers 405 with its own methods, never
a 422 for an id that is not a number."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import Api


@pytest.mark.parametrize(
    ("path", "body", "loc"),
    [
        ("/api/robot/jog", {"joint": True, "delta": 0.1}, ["body", "joint"]),
        ("/api/robot/jog", {"joint": "1", "delta": 0.1}, ["body", "joint"]),
        ("/api/robot/jog", {"joint": 1.5, "delta": 0.1}, ["body", "joint"]),
        ("/api/robot/move", {"x": False}, ["body", "x"]),
        ("/api/robot/move", {"x": "0.5"}, ["body", "x"]),
        ("/api/viewer/focus", {"point": [0, 0, False]}, ["body", "point", 2]),
        ("/api/readings", {"plot_id": 1, "force_n": 70, "taken_at": 0}, ["body", "taken_at"]),
        ("/api/readings", {"plot_id": True, "force_n": 70}, ["body", "plot_id"]),
        ("/api/datasets/twin", {"frames": 1, "stereo": 0}, ["body", "stereo"]),
        (
            "/api/runs",
            {
                "cloud_id": 1,
                "pipeline": "stalks",
                "params": {"ground": {"fallback_percentile": False}},
            },
            ["body", "stalks", "params", "ground", "fallback_percentile"],
        ),
        (
            "/api/runs",
            {"cloud_id": 1, "pipeline": "cylinder", "params": {"min_inliers": "30"}},
            ["body", "cylinder", "params", "min_inliers"],
        ),
        (
            "/api/batches",
            {"dataset_ids": [1], "pipeline": "grasp", "params": {"noise_factor": True}},
            ["body", "grasp", "params", "noise_factor"],
        ),
        (
            "/api/maps",
            {"dataset_ids": [1], "params": {"track": {"low_m": False}}},
            ["body", "params", "track", "low_m"],
        ),
    ],
)
def test_a_body_of_the_wrong_json_type_is_422_naming_it(
    api: Api, path: str, body: dict[str, Any], loc: list[Any]
) -> None:
    r = api.client.post(path, json=body, headers=api.auth("operator"))
    assert r.status_code == 422, r.text
    assert [e["loc"] for e in r.json()["detail"]] == [loc]


def test_a_whole_number_written_with_a_point_is_an_integer(api: Api) -> None:
    plot = api.ok("POST", "/api/plots", "labeller", json={"row": "strict", "plot": "1"})
    body = {"plot_id": float(plot["id"]), "force_n": 70}
    reading = api.ok("POST", "/api/readings", "labeller", json=body)
    assert reading["plot_id"] == plot["id"]


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("PATCH", "/api/labels/export.csv", "GET, HEAD"),
        ("GET", "/api/datasets/twin", "POST"),
        ("GET", "/api/readings/import", "POST"),
    ],
)
def test_a_literal_path_beside_an_id_is_405_with_its_methods(
    api: Api, method: str, path: str, allow: str
) -> None:
    r = api.client.request(method, path, headers=api.auth("operator"))
    assert r.status_code == 405, r.text
    assert r.headers["allow"] == allow


def test_an_id_that_is_not_a_number_is_no_route(api: Api) -> None:
    r = api.client.get("/api/labels/first", headers=api.auth("viewer"))
    assert r.status_code == 404 and isinstance(r.json()["detail"], str)
