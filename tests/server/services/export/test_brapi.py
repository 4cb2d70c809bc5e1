"""The BrAPI v2.1 models and the export of a real store (SQLite, migrated, rows of every kind):
the models refuse wrong types, missing required fields, unknown keys and values outside the
specification's enums; the export validates as BrAPI list responses and has the units,
positions, observations, timestamps, collectors and counts the store's rows call for; the
folder is written whole or not at all."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from brapi_support import T0, at, fill_store
from pydantic import BaseModel, ValidationError
from sqlmodel import Session

from pipeline.errors import StalkbotError
from server.services.export.brapi import (
    ListResponse,
    Observation,
    ObservationUnit,
    ObservationVariable,
    dump,
    envelope,
)
from server.services.export.brapi_export import (
    COUNT,
    DIAMETER,
    RESISTANCE,
    RESOURCES,
    BrapiExport,
    export_store,
    write_folder,
)
from server.settings import Settings
from server.store.db import make_engine

MODELS: dict[str, type[BaseModel]] = {
    "observationvariables": ObservationVariable,
    "observationunits": ObservationUnit,
    "observations": Observation,
}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[BrapiExport, dict[str, int]]:
    data = tmp_path_factory.mktemp("store")
    ids = fill_store(data)
    engine = make_engine(Settings(data=data).database())
    with Session(engine) as session:
        export = export_store(session, study_db_id="study-7")
    engine.dispose()
    return export, ids


GOOD_OBSERVATION = {
    "observationDbId": "o1",
    "observationUnitDbId": "u1",
    "observationVariableDbId": "v1",
    "value": "72.31",
    "observationTimeStamp": "2026-06-01T10:00:00Z",
    "collector": "op",
}


def test_a_good_observation_validates_and_dumps_as_given() -> None:
    obs = Observation.model_validate(GOOD_OBSERVATION)
    assert obs.observationTimeStamp == T0
    assert dump(obs) == GOOD_OBSERVATION


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"value": 72.35}, "string_type"),  # BrAPI values are strings
        ({"observationTimeStamp": "2026-06-01T10:00:00"}, "timezone_aware"),
        ({"observationTimeStamp": "yesterday"}, "datetime"),
        ({"observationDbId": None}, "string_type"),
        ({"collecter": "op"}, "extra_forbidden"),
        ({"season": {"seasonName": "summer"}}, "missing"),  # seasonDbId is required
    ],
)
def test_a_wrong_observation_fails(change: dict[str, Any], problem: str) -> None:
    with pytest.raises(ValidationError) as caught:
        Observation.model_validate({**GOOD_OBSERVATION, **change})
    assert problem in caught.value.errors()[0]["type"]


def test_required_fields_and_enums_of_variables_and_units(store: Any) -> None:
    export, _ = store
    variable = dump(export.variables[0])
    for required in ("observationVariableDbId", "observationVariableName", "trait", "scale"):
        with pytest.raises(ValidationError, match=required):
            ObservationVariable.model_validate({k: v for k, v in variable.items() if k != required})
    broken = {**variable, "scale": {k: v for k, v in variable["scale"].items() if k != "scaleDbId"}}
    with pytest.raises(ValidationError, match="scaleDbId"):  # required in VariableBaseClass
        ObservationVariable.model_validate(broken)
    broken = {**variable, "scale": {**variable["scale"], "dataType": "Number"}}
    with pytest.raises(ValidationError, match="Numerical"):
        ObservationVariable.model_validate(broken)
    unit = dump(export.units[-1])
    position = {**unit["observationUnitPosition"], "positionCoordinateXType": "METRES"}
    with pytest.raises(ValidationError, match="MEASURED_COL"):
        ObservationUnit.model_validate({**unit, "observationUnitPosition": position})
    with pytest.raises(ValidationError, match="observationUnitDbId"):
        ObservationUnit.model_validate(
            {k: v for k, v in unit.items() if k != "observationUnitDbId"}
        )
    level = {**unit["observationUnitPosition"]["observationLevel"], "levelOrder": "4"}
    position = {**unit["observationUnitPosition"], "observationLevel": level}
    with pytest.raises(ValidationError, match="int"):
        ObservationUnit.model_validate({**unit, "observationUnitPosition": position})


def test_the_envelope_pages_as_the_specification_says() -> None:
    items = [Observation(observationDbId=f"o{i}") for i in range(5)]
    middle = dump(envelope(Observation, items, page=1, page_size=2))
    assert middle["metadata"] == {
        "datafiles": [],
        "pagination": {"currentPage": 1, "pageSize": 2, "totalCount": 5, "totalPages": 3},
        "status": [],
    }
    assert [o["observationDbId"] for o in middle["result"]["data"]] == ["o2", "o3"]
    last = dump(envelope(Observation, items, page=2, page_size=2))
    assert last["metadata"]["pagination"]["pageSize"] == 1  # the items returned
    past = dump(envelope(Observation, items, page=9, page_size=2))
    assert past["result"]["data"] == [] and past["metadata"]["pagination"]["totalCount"] == 5
    with pytest.raises(ValidationError, match="metadata"):
        ListResponse[Observation].model_validate({"result": {"data": []}})


def test_the_export_validates_as_brapi_list_responses(store: Any) -> None:
    export, _ = store
    for resource, model in MODELS.items():
        text = json.dumps(dump(export.envelope(resource)))
        parsed = ListResponse[model].model_validate_json(text)  # type: ignore[valid-type]
        assert dump(parsed) == json.loads(text)
    doc = export.document()
    assert set(doc) == {"observationVariables", "observationUnits", "observations"}
    assert doc["observations"]["metadata"]["pagination"]["totalCount"] == 5


def test_variables_have_trait_method_and_scale(store: Any) -> None:
    export, _ = store
    by_id = {v.observationVariableDbId: v for v in export.variables}
    assert set(by_id) == {RESISTANCE, DIAMETER, COUNT}
    assert by_id[RESISTANCE].scale.units == "N" and by_id[RESISTANCE].scale.dataType == "Numerical"
    assert by_id[DIAMETER].scale.units == "mm"
    assert by_id[COUNT].method.methodClass == "Counting"
    assert by_id[RESISTANCE].trait.traitName == "rind penetration resistance"


def test_units_are_plants_of_labels_with_readings_and_their_plots(store: Any) -> None:
    export, ids = store
    units = {u.observationUnitDbId: u for u in export.units}
    p1, p2 = f"stalkbot-plot-{ids['p1']}", f"stalkbot-plot-{ids['p2']}"
    s1, s3 = f"stalkbot-label-{ids['s1']}", f"stalkbot-label-{ids['s3']}"
    # s2 and s4 have no readings, p3 nothing at all; plots come before plants
    assert list(units) == [p1, p2, s1, s3]
    plot = units[p1]
    assert plot.germplasmName == "BTx623" and plot.observationUnitName == "row 1 plot 101"
    assert plot.studyDbId == "study-7"
    pos = plot.observationUnitPosition
    assert pos is not None and pos.observationLevel is not None
    assert (pos.observationLevel.levelName, pos.observationLevel.levelCode) == ("plot", "101")
    assert (pos.positionCoordinateY, pos.positionCoordinateYType) == ("1", "PLANTED_ROW")
    row_a = units[p2].observationUnitPosition
    assert row_a is not None and row_a.positionCoordinateY is None  # row "A" is no number

    plant = units[s1].observationUnitPosition
    assert plant is not None and plant.observationLevel is not None
    assert plant.observationLevel.levelName == "plant" and plant.observationLevel.levelOrder == 4
    [up] = plant.observationLevelRelationships or []
    assert (up.levelName, up.levelCode, up.observationUnitDbId) == ("plot", "101", p1)
    # base (0.5, 0.1, 0.02) in a cloud whose pose moves it by (10, 2, 0): the world position
    assert (plant.positionCoordinateX, plant.positionCoordinateXType) == ("10.500", "MEASURED_COL")
    assert (plant.positionCoordinateY, plant.positionCoordinateYType) == ("2.100", "MEASURED_ROW")
    assert units[s1].additionalInfo == {
        "positionFrame": "world",
        "positionCoordinateZ": "0.020",
        "cloudId": str(ids["c1"]),
        "labelStatus": "accepted",
    }
    unposed = units[s3].observationUnitPosition
    assert unposed is not None and unposed.positionCoordinateX == "1.250"
    assert (units[s3].additionalInfo or {})["positionFrame"] == f"cloud {ids['c2']}"


def test_observations_of_readings_and_stalk_counts(store: Any) -> None:
    export, ids = store
    obs = {o.observationDbId: o for o in export.observations}
    r1, r2, r3 = (f"stalkbot-reading-{ids[r]}" for r in ("r1", "r2", "r3"))
    count = f"stalkbot-plot-{ids['p1']}-stalk-count"
    assert list(obs) == [f"{r1}-force", f"{r1}-diameter", f"{r2}-force", f"{r3}-diameter", count]
    force, diameter = obs[f"{r1}-force"], obs[f"{r1}-diameter"]
    assert (force.value, force.observationVariableDbId) == ("72.31", RESISTANCE)
    assert (diameter.value, diameter.observationVariableDbId) == ("18.30", DIAMETER)
    assert force.observationUnitDbId == f"stalkbot-label-{ids['s1']}"
    assert force.observationTimeStamp == at(10) and force.collector == "op"
    assert force.uploadedBy == "op" and force.germplasmName == "BTx623"
    assert force.studyDbId == "study-7"
    assert force.additionalInfo == {"source": "automated", "readingId": str(ids["r1"]),
                                    "outcome": "measured"}  # fmt: skip
    assert dump(force)["observationTimeStamp"] == "2026-06-01T10:10:00Z"
    plot_reading = obs[f"{r2}-force"]
    assert plot_reading.observationUnitDbId == f"stalkbot-plot-{ids['p2']}"
    assert plot_reading.collector == "kim" and plot_reading.uploadedBy is None
    assert (plot_reading.additionalInfo or {})["notes"] == "hand penetrometer"
    # p1's accepted labels are s1 and s2 (s4 is rejected); p2 has only a proposed one
    stalks = obs[count]
    assert (stalks.value, stalks.observationVariableDbId) == ("2", COUNT)
    assert stalks.observationTimeStamp == at(3) and stalks.collector == "ana"
    assert not any(o.endswith("stalk-count") and str(ids["p2"]) in o for o in obs)
    # what was left out is said, in the observations' status too
    assert len(export.warnings) == 2
    assert (
        f"ids {ids['r4']}" in export.warnings[0]
        and "neither a label nor a plot" in (export.warnings[0])
    )
    assert f"ids {ids['r5']}" in export.warnings[1]
    status = dump(export.envelope("observations"))["metadata"]["status"]
    assert [s["messageType"] for s in status] == ["WARNING", "WARNING"]


def test_the_ids_are_stable(tmp_path: Path, store: Any) -> None:
    export, _ = store
    fill_store(tmp_path)
    engine = make_engine(Settings(data=tmp_path).database())
    with Session(engine) as session:
        again = export_store(session, study_db_id="study-7")
    engine.dispose()
    assert again.document() == export.document()


def test_the_folder_appears_whole(tmp_path: Path, store: Any) -> None:
    export, _ = store
    out = tmp_path / "brapi"
    written = write_folder(export, out)
    assert [p.name for p in written] == [f"{r}.json" for r in RESOURCES]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in written)
    for resource, model in MODELS.items():
        text = (out / f"{resource}.json").read_text()
        ListResponse[model].model_validate_json(text)  # type: ignore[valid-type]
    assert [p.name for p in tmp_path.iterdir()] == ["brapi"]  # no temporary folder left
    empty = tmp_path / "empty"
    empty.mkdir()
    write_folder(export, empty)
    assert len(list(empty.iterdir())) == 3
    with pytest.raises(StalkbotError, match="not an empty folder"):
        write_folder(export, out)
    with pytest.raises(StalkbotError, match="parent folder"):
        write_folder(export, tmp_path / "missing" / "brapi")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["brapi", "empty"]
