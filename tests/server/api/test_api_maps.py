"""``/api/maps``: a row map of two stored datasets as a job, its JSON, plot (PNG) and table
(CSV), stored as the job's result; requests refused before a job starts, and a map that
fails."""

from __future__ import annotations

import csv
import io
import uuid
from pathlib import Path

import numpy as np
import pytest
from api_support import Api
from rowmap_support import row_stalks, write_row_dataset
from sqlmodel import Session

from pipeline.stalks.rowmap import CSV_COLUMNS
from server.store.models import Dataset, Job, JobStatus

STALKS = row_stalks(2.2, 0.1, gap=(0.8, 1.3))


def store_dataset(api: Api, frame_xs: np.ndarray, seed: int) -> int:
    """A synthetic row dataset written under the data folder and recorded in the store."""
    rel = f"datasets/map-{uuid.uuid4().hex}"
    write_row_dataset(api.settings.data / rel, frame_xs, STALKS, seed=seed)
    with Session(api.app.state.engine) as s:
        ds = Dataset(name="row", kind="ingest", path=rel, profile="recorded",
                     frames=len(frame_xs), manifest_sha256="")  # fmt: skip
        s.add(ds)
        s.commit()
        return int(ds.id or 0)


@pytest.fixture(scope="module")
def row_ids(api: Api) -> list[int]:
    return [
        store_dataset(api, np.arange(0.4, 1.05, 0.15), 1),
        store_dataset(api, np.arange(1.12, 1.8, 0.15), 2),
    ]


def test_a_map_job_and_its_json_plot_and_table(api: Api, row_ids: list[int]) -> None:
    body = {"dataset_ids": row_ids, "params": {"stitch": "poses", "bin_m": 0.5}}
    started = api.ok("POST", "/api/maps", json=body)
    assert started["status"] in ("queued", "running")
    job = api.wait(started["id"])
    assert job["status"] == "done", job
    assert job["kind"] == "map" and job["result"]["summary"]["stalks"] == 8
    m = api.ok("GET", f"/api/maps/{started['id']}", "viewer")
    assert m["status"] == "done" and m["dataset_ids"] == row_ids
    assert m["params"]["bin_m"] == 0.5 and m["params"]["window"] == 5  # the defaults filled in
    assert m["summary"]["gaps"] == 1 and m["summary"]["datasets"] == 2
    assert len(m["map"]["stalks"]) == 8 and [b["count"] for b in m["map"]["bins"]] == [4, 1, 3]

    r = api.client.get(f"/api/maps/{started['id']}/plot.png", headers=api.auth("viewer"))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    plot = api.settings.data / job["result"]["plot"]
    assert plot.parent.name == "maps" and plot.read_bytes() == r.content

    r = api.client.get(f"/api/maps/{started['id']}/map.csv", headers=api.auth("viewer"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 8
    assert "attachment" in r.headers["content-disposition"]

    listed = api.ok("GET", "/api/jobs?kind=map", "viewer")
    assert started["id"] in [j["id"] for j in listed["items"]]


def test_requests_refused_before_a_job(api: Api, row_ids: list[int]) -> None:
    def post(body: object) -> int:
        return api.client.post("/api/maps", json=body, headers=api.auth()).status_code

    assert post({"dataset_ids": [row_ids[0], 2_000_000_000]}) == 404
    assert post({"dataset_ids": [row_ids[0], row_ids[0]]}) == 422
    assert post({"dataset_ids": []}) == 422
    assert post({"dataset_ids": row_ids, "params": {"bin_m": 0}}) == 422
    assert post({"dataset_ids": row_ids, "params": {"stalk_set": "nope"}}) == 422
    assert post({"dataset_ids": row_ids, "extra": 1}) == 422
    r = api.client.post("/api/maps", json={"dataset_ids": row_ids}, headers=api.auth("labeller"))
    assert r.status_code == 403


def test_a_map_that_fails_and_jobs_that_are_not_maps(api: Api, row_ids: list[int]) -> None:
    far = store_dataset(api, np.arange(30.0, 30.3, 0.1), 3)
    started = api.ok("POST", "/api/maps", json={"dataset_ids": [row_ids[0], far]})
    job = api.wait(started["id"])
    assert job["status"] == "failed" and "of the row uncovered" in job["error"], job
    m = api.ok("GET", f"/api/maps/{started['id']}", "viewer")
    assert m["map"] is None and m["summary"] is None and m["error"] == job["error"]
    for tail in ("plot.png", "map.csv"):
        r = api.client.get(f"/api/maps/{started['id']}/{tail}", headers=api.auth("viewer"))
        assert r.status_code == 409 and "failed" in r.json()["detail"]
    with Session(api.app.state.engine) as s:
        other = Job(kind="run", status=JobStatus.done, result={})
        s.add(other)
        s.commit()
        other_id = other.id
    for tail in ("", "/plot.png", "/map.csv"):
        r = api.client.get(f"/api/maps/{other_id}{tail}", headers=api.auth("viewer"))
        assert r.status_code == 404 and "not a row map" in r.json()["detail"]


def test_a_map_whose_plot_file_is_gone(api: Api, row_ids: list[int]) -> None:
    with Session(api.app.state.engine) as s:
        gone = Job(kind="map", status=JobStatus.done, result={"plot": "maps/gone.png", "map": {}})
        s.add(gone)
        s.commit()
        gone_id = gone.id
    r = api.client.get(f"/api/maps/{gone_id}/plot.png", headers=api.auth("viewer"))
    assert r.status_code == 410
    assert not Path(api.settings.data / "maps" / "gone.png").exists()
