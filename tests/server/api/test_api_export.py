"""``GET /api/export/brapi``: the readings and stalk counts stored through the API, as BrAPI
v2.1 list responses that validate against the models; one list with ``?resource=``, paged with
``?page=`` and ``?pageSize=`` as BrAPI pages; bad queries are 422s.

The module has an app of its own: the export reads every stored reading and label."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_support import Api, open_api, upload

from pipeline.cloud import PointCloud, write_cloud
from server.api.schemas import MAX_ID
from server.services.export.brapi import (
    ListResponse,
    Observation,
    ObservationUnit,
    ObservationVariable,
)

URL = "/api/export/brapi"


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with open_api(tmp_path_factory.mktemp("export")) as api:
        yield api


@pytest.fixture(scope="module")
def stored(own: Api, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A plot with two accepted labels, one measured twice, and a reading of the plot alone."""
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (300, 3))
    path = write_cloud(PointCloud(xyz), tmp_path_factory.mktemp("c") / "plot.ply")
    cloud_id = int(upload(own, path).json()["id"])
    plot = own.ok("POST", "/api/plots", "labeller", json={"row": "3", "plot": "12",
                                                          "accession": "PI 1"})  # fmt: skip
    labels = [
        own.ok("POST", "/api/labels", "labeller", json={
            "cloud_id": cloud_id, "base": [x, 0.2, 0.0], "top": [x, 0.2, 1.0], "radius": 0.01,
            "status": "accepted", "plot_id": plot["id"]})
        for x in (0.25, 0.75)
    ]  # fmt: skip
    readings = [
        own.ok("POST", "/api/readings", "labeller", json=body)
        for body in (
            {"label_id": labels[0]["id"], "force_n": 80.5, "diameter_m": 0.02,
             "taken_at": "2026-07-01T09:30:00+02:00"},
            {"label_id": labels[0]["id"], "force_n": 81.0, "taken_by": "kim"},
            {"plot_id": plot["id"], "diameter_m": 0.015},
        )
    ]  # fmt: skip
    return {"cloud_id": cloud_id, "plot": plot, "labels": labels, "readings": readings}


def test_the_whole_export(own: Api, stored: dict[str, Any]) -> None:
    doc = own.ok("GET", URL, "viewer")
    assert set(doc) == {"observationVariables", "observationUnits", "observations"}
    variables = ListResponse[ObservationVariable].model_validate(doc["observationVariables"])
    units = ListResponse[ObservationUnit].model_validate(doc["observationUnits"])
    observations = ListResponse[Observation].model_validate(doc["observations"])
    assert len(variables.result.data) == 3
    plot, (first, _) = stored["plot"], stored["labels"]
    assert [u.observationUnitDbId for u in units.result.data] == [
        f"stalkbot-plot-{plot['id']}",
        f"stalkbot-label-{first['id']}",  # the second label has no reading
    ]
    assert units.result.data[0].germplasmName == "PI 1"
    plant = units.result.data[1].observationUnitPosition
    assert plant is not None and plant.positionCoordinateX == "0.250"
    assert (units.result.data[1].additionalInfo or {})["positionFrame"] == (
        f"cloud {stored['cloud_id']}"  # an upload's pose is not known
    )
    r1, r2, r3 = (r["id"] for r in stored["readings"])
    by_id = {o.observationDbId: o for o in observations.result.data}
    assert list(by_id) == [
        f"stalkbot-reading-{r1}-force",
        f"stalkbot-reading-{r1}-diameter",
        f"stalkbot-reading-{r2}-force",
        f"stalkbot-reading-{r3}-diameter",
        f"stalkbot-plot-{plot['id']}-stalk-count",
    ]
    force = by_id[f"stalkbot-reading-{r1}-force"]
    assert force.value == "80.50" and force.collector == force.uploadedBy
    assert force.collector is not None and force.collector.startswith("labeller-")
    stamp = doc["observations"]["result"]["data"][0]["observationTimeStamp"]
    assert stamp == "2026-07-01T07:30:00Z"  # stored in UTC
    assert by_id[f"stalkbot-reading-{r2}-force"].collector == "kim"
    assert by_id[f"stalkbot-reading-{r3}-diameter"].value == "15.00"
    assert by_id[f"stalkbot-plot-{plot['id']}-stalk-count"].value == "2"
    assert doc["observations"]["metadata"]["pagination"] == {
        "currentPage": 0,
        "pageSize": 5,
        "totalCount": 5,
        "totalPages": 1,
    }


def test_one_list_paged(own: Api, stored: dict[str, Any]) -> None:
    whole = own.ok("GET", URL, "viewer")["observations"]["result"]["data"]
    pages = []
    for page in range(3):
        answer = own.ok(
            "GET", URL, "viewer", params={"resource": "observations", "page": page, "pageSize": 2}
        )
        ListResponse[Observation].model_validate(answer)
        assert answer["metadata"]["pagination"] == {
            "currentPage": page,
            "pageSize": 2 if page < 2 else 1,
            "totalCount": 5,
            "totalPages": 3,
        }
        pages += answer["result"]["data"]
    assert pages == whole
    units = own.ok("GET", URL, "viewer", params={"resource": "observationunits"})
    assert len(ListResponse[ObservationUnit].model_validate(units).result.data) == 2
    beyond = own.ok("GET", URL, "viewer", params={"resource": "observations", "page": MAX_ID})
    assert beyond["result"]["data"] == [] and beyond["metadata"]["pagination"]["totalCount"] == 5
    # without ?resource=, each list is paged alike
    doc = own.ok("GET", URL, "viewer", params={"page": 1, "pageSize": 2})
    assert [len(doc[k]["result"]["data"]) for k in sorted(doc)] == [0, 1, 2]


@pytest.mark.parametrize(
    "query",
    [
        {"resource": "variables"},
        {"pageSize": 0},
        {"pageSize": 10_001},
        {"page": -1},
        {"page": MAX_ID + 1},
        {"page": "first"},
    ],
)
def test_bad_queries_are_422(own: Api, query: dict[str, Any]) -> None:
    r = own.client.get(URL, params=query, headers=own.auth("viewer"))
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][:2] == ["query", next(iter(query))]


def test_an_empty_store_exports_the_variables(tmp_path: Path) -> None:
    with open_api(tmp_path) as api:
        doc = api.ok("GET", URL, "viewer")
    assert len(doc["observationVariables"]["result"]["data"]) == 3
    assert doc["observations"]["result"]["data"] == []
    assert doc["observations"]["metadata"]["pagination"]["totalPages"] == 0
