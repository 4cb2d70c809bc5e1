"""Penetrometer readings: a label or a plot link is required, a retried POST with the same
``request_id`` stores one reading, the CSV import takes good rows and reports refused lines, the
CSV export, a label with readings cannot be deleted; the Appendix E review answers 409 until
there are stalks with automated and manual readings, then its figures.

The module has an app of its own: the penetrometer review reads every stored reading."""

from __future__ import annotations

import asyncio
import csv
import io
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from api_support import Api, open_api, upload
from sqlalchemy import event
from sqlalchemy.engine import make_url

from pipeline.cloud import PointCloud, write_cloud
from server.store.models import Reading, ReadingSource


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with open_api(tmp_path_factory.mktemp("readings")) as api:
        yield api


@pytest.fixture(scope="module")
def cloud_id(own: Api, tmp_path_factory: pytest.TempPathFactory) -> int:
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (300, 3))
    path = write_cloud(PointCloud(xyz), tmp_path_factory.mktemp("c") / "plot.ply")
    return int(upload(own, path).json()["id"])


def _label(api: Api, cloud_id: int, x: float = 0.0) -> int:
    body = {"cloud_id": cloud_id, "base": [x, 0, 0], "top": [x, 0, 1.2], "radius": 0.011}
    return int(api.ok("POST", "/api/labels", "labeller", json=body)["id"])


def test_penetrometer_review_is_409_without_data(own: Api) -> None:
    r = own.client.get("/api/review/penetrometer", headers=own.auth("viewer"))
    assert r.status_code == 409 and "automated and manual" in r.json()["detail"]


def test_a_reading_needs_a_label_or_a_plot(own: Api, cloud_id: int) -> None:
    r = own.client.post("/api/readings", json={"force_n": 70.0}, headers=own.auth("labeller"))
    assert r.status_code == 422 and "label_id or plot_id" in r.text
    for link, name in (({"label_id": 999_999}, "label"), ({"plot_id": 999_999}, "plot")):
        r = own.client.post(
            "/api/readings", json={"force_n": 70.0, **link}, headers=own.auth("labeller")
        )
        assert r.status_code == 404 and f"{name} 999999 does not exist" in r.text
    label_id = _label(own, cloud_id)
    for bad, words in (
        ({"force_n": -1.0}, "force_n"),
        ({"diameter_m": 0.0}, "diameter_m"),
        ({"force_n": float("nan")}, "force_n"),
        ({"force_trace_n": [1.0, 2.0]}, "go together"),
        ({"taken_at": "2026-06-01T10:00:00"}, "time zone"),
        ({"source": "guess"}, "source"),
    ):
        r = own.send_json("POST", "/api/readings", {"label_id": label_id, **bad}, "labeller")
        assert r.status_code == 422 and words in r.text, (bad, r.text)

    body = {
        "label_id": label_id,
        "source": "automated",
        "force_n": 75.5,
        "diameter_m": 0.021,
        "force_trace_n": [0.0, 40.0, 75.5, 10.0],
        "trace_t_s": [0.0, 0.1, 0.2, 0.3],
        "taken_at": "2026-06-01T10:00:00Z",
        "notes": "first",
    }
    made = own.ok("POST", "/api/readings", "labeller", json=body)
    assert made["source"] == "automated" and made["force_n"] == 75.5
    assert made["taken_by"].startswith("labeller") and made["taken_at"].startswith("2026-06-01T10")
    detail = own.ok("GET", f"/api/readings/{made['id']}", "viewer")
    assert detail["force_trace_n"] == body["force_trace_n"]
    assert detail["trace_t_s"] == body["trace_t_s"]
    listed = own.ok("GET", "/api/readings", "viewer", params={"label_id": label_id})
    assert [x["id"] for x in listed["items"]] == [made["id"]]
    # a label with readings stays
    r = own.client.delete(f"/api/labels/{label_id}", headers=own.auth("labeller"))
    assert r.status_code == 409 and "reading" in r.json()["detail"]
    r = own.client.get("/api/readings/999999", headers=own.auth("viewer"))
    assert r.status_code == 404


def test_a_retried_post_stores_one_reading(own: Api, cloud_id: int) -> None:
    label_id = _label(own, cloud_id, 0.3)
    body = {"label_id": label_id, "force_n": 60.0, "request_id": "tablet-7-0001"}
    first = own.client.post("/api/readings", json=body, headers=own.auth("labeller"))
    again = own.client.post("/api/readings", json=body, headers=own.auth("labeller"))
    assert first.status_code == 201 and again.status_code == 200, (first.text, again.text)
    assert first.json() == again.json()
    listed = own.ok("GET", "/api/readings", "viewer", params={"label_id": label_id})
    assert listed["total"] == 1


def test_csv_import_reports_refused_lines_and_export(own: Api, cloud_id: int) -> None:
    plot = own.ok("POST", "/api/plots", "labeller", json={"row": "R3", "plot": "P12"})
    r = own.client.post(
        "/api/plots", json={"row": "R3", "plot": "P12"}, headers=own.auth("labeller")
    )
    assert r.status_code == 409 and f"plot {plot['id']}" in r.json()["detail"]
    label_id = _label(own, cloud_id, 0.6)
    text = (
        "row,plot,label_id,force_n,diameter_mm,taken_by,taken_at,notes,request_id\n"
        "R3,P12,,71.5,21,ana,2026-06-02T09:00:00Z,ok,imp-1\n"  # line 2: taken
        f",,{label_id},68.0,22,ana,,,imp-2\n"  # line 3: taken
        "R9,P99,,70.0,20,ana,,,\n"  # line 4: no such plot
        "R3,P12,,-5,20,ana,,,\n"  # line 5: negative force
        "R3,P12,,70.0,20,ana,,,imp-1\n"  # line 6: request_id taken above
        ",,,70.0,20,ana,,,\n"  # line 7: neither label nor plot
        ",,999999,70.0,20,ana,,,\n"  # line 8: unknown label
        "R3,P12,,70.0,20,ana,yesterday,,\n"  # line 9: not a time
    )
    files = {"file": ("field.csv", text.encode(), "text/csv")}
    report = own.ok("POST", "/api/readings/import", "labeller", files=files)
    assert report["taken"] == 2 and len(report["ids"]) == 2
    refused = {x["line"]: x["reason"] for x in report["refused"]}
    assert sorted(refused) == [4, 5, 6, 7, 8, 9], refused
    assert "R9" in refused[4] and "force_n" in refused[5] and "imp-1" in refused[6]
    assert "label_id or plot_id" in refused[7] and "label 999999" in refused[8]
    by_plot = own.ok("GET", "/api/readings", "viewer", params={"plot_id": plot["id"]})
    assert by_plot["total"] == 1
    (taken,) = by_plot["items"]
    assert taken["diameter_m"] == pytest.approx(0.021) and taken["taken_by"] == "ana"
    assert taken["source"] == "manual" and taken["request_id"] == "imp-1"

    r = own.client.post(
        "/api/readings/import",
        files={"file": ("x.csv", b"a,b\n1,2\n", "text/csv")},
        headers=own.auth("labeller"),
    )
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "file"] and "force_n" in error["msg"]
    r = own.client.post(
        "/api/readings/import",
        files={"file": ("x.csv", b"\xff\xfe\x00bad", "text/csv")},
        headers=own.auth("labeller"),
    )
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"][0]["msg"]

    r = own.client.get("/api/readings/export.csv", headers=own.auth("viewer"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    mine = next(row for row in rows if int(row["id"]) == taken["id"])
    assert mine["row"] == "R3" and mine["plot"] == "P12" and float(mine["force_n"]) == 71.5


def test_penetrometer_review_with_data(own: Api, cloud_id: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    manual, differences = [], []
    for k in range(6):
        label_id = _label(own, cloud_id, 1.0 + 0.1 * k)
        truth = rng.normal(76.0, 8.0)
        readings = [{"source": "automated", "force_n": truth + rng.normal(0, 2.0)}]
        readings += [{"source": "manual", "force_n": truth + rng.normal(0, 2.0)} for _ in range(6)]
        for body in readings:
            own.ok("POST", "/api/readings", "labeller", json={"label_id": label_id, **body})
        mine = [b["force_n"] for b in readings[1:]]
        manual += mine
        differences.append(readings[0]["force_n"] - np.mean(mine))
    review = own.ok("GET", "/api/review/penetrometer", "viewer")
    # the two stalks of the earlier tests have automated or manual readings, not both
    assert review["stalks"] == 6 and review["automated"] == 6 and review["manual"] == 36
    assert review["mean_manual_n"] == pytest.approx(np.mean(manual), rel=1e-12)
    assert review["differences_n"] == pytest.approx(differences, rel=1e-12)
    result = review["result"]
    assert result["margin_n"] == pytest.approx(0.15 * review["mean_manual_n"])
    assert review["equivalent"] == (result["reject_lower"] and result["reject_upper"])
    assert review["equivalent"]


def _burst(own: Api, bodies: list[dict[str, Any]]) -> tuple[list[httpx.Response], int]:
    """``bodies`` POSTed at once while the writer is in a commit that waits: SQLite's write lock
    is held by another connection, one reading is handed to the writer and taken into a
    transaction (the writer's queue empties), then the POSTs are sent on one event loop until
    all wait in the writer's queue, and the lock is let go. The responses (in order) and the
    transactions committed meanwhile (SQLAlchemy's commit event on the app's real engine).
    Reading the queue's length only observes the writer; it changes nothing."""
    writer = own.app.state.readings
    engine = own.app.state.engine
    holder = sqlite3.connect(make_url(own.settings.database()).database, isolation_level=None)
    count = [0]

    def on_commit(_conn: object) -> None:
        count[0] += 1

    async def until(what: str, done: Callable[[], bool]) -> None:
        deadline = time.monotonic() + 8.0  # within SQLite's busy timeout (10 s)
        while not done():
            assert time.monotonic() < deadline, what
            await asyncio.sleep(0.005)

    async def post_all() -> list[httpx.Response]:
        holder.execute("BEGIN IMMEDIATE")
        try:
            first = asyncio.ensure_future(
                writer.store(Reading(**bodies[0], source=ReadingSource.manual, taken_by="t"))
            )
            await asyncio.sleep(0)
            await until("the writer took the first reading", lambda: writer._queue.qsize() == 0)
            transport = httpx.ASGITransport(app=own.app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
                posts = [
                    asyncio.ensure_future(
                        client.post("/api/readings", json=b, headers=own.auth("labeller"))
                    )
                    for b in bodies
                ]
                await until(
                    f"all {len(bodies)} POSTs wait in the writer's queue",
                    lambda: writer._queue.qsize() == len(bodies),
                )
                holder.execute("ROLLBACK")
                responses = await asyncio.gather(*posts)
            await first
            return responses
        finally:
            if holder.in_transaction:
                holder.execute("ROLLBACK")

    own.ok("POST", "/api/readings", "labeller", json=bodies[0])  # the token is known from now
    event.listen(engine, "commit", on_commit)
    try:
        responses = asyncio.run(post_all())
    finally:
        event.remove(engine, "commit", on_commit)
        holder.close()
    return responses, count[0]


def test_concurrent_posts_share_a_transaction(own: Api) -> None:
    """20 POSTs arriving while a commit waits are committed together: two transactions (the
    waiting one, then the 20), where a commit per POST would be 21."""
    plot = own.ok("POST", "/api/plots", "labeller", json={"row": "R5", "plot": "P1"})
    bodies = [{"plot_id": plot["id"], "force_n": 50.0 + i} for i in range(20)]
    responses, commits = _burst(own, bodies)
    assert [r.status_code for r in responses] == [201] * 20, [r.text for r in responses]
    assert commits == 2
    made = [r.json() for r in responses]
    assert [m["force_n"] for m in made] == [b["force_n"] for b in bodies]
    assert len({m["id"] for m in made}) == 20
    listed = own.ok("GET", "/api/readings", "viewer", params={"plot_id": plot["id"]})
    forces = sorted(x["force_n"] for x in listed["items"])
    assert forces == sorted([50.0, 50.0] + [b["force_n"] for b in bodies])  # warm-up, first


def test_a_refused_batch_answers_each_post_with_its_own_outcome(own: Api, cloud_id: int) -> None:
    """Ten good POSTs, one of a plot and one of a label that do not exist, committed as one
    batch: the database refuses it, so each reading is stored alone: the good ones 201 (a
    transaction each), the bad ones a 404 naming what is missing, nothing stored for them."""
    plot = own.ok("POST", "/api/plots", "labeller", json={"row": "R5", "plot": "P2"})
    label_id = _label(own, cloud_id, 2.0)
    bodies: list[dict[str, Any]] = [{"plot_id": plot["id"], "force_n": 60.0 + i} for i in range(5)]
    bodies += [{"plot_id": 999_999, "force_n": 1.0}, {"label_id": 999_998, "force_n": 2.0}]
    bodies += [{"label_id": label_id, "force_n": 70.0 + i} for i in range(5)]
    responses, commits = _burst(own, bodies)
    codes = [r.status_code for r in responses]
    assert codes == [201] * 5 + [404, 404] + [201] * 5, [r.text for r in responses]
    assert responses[5].json()["detail"] == "plot 999999 does not exist"
    assert responses[6].json()["detail"] == "label 999998 does not exist"
    assert commits == 1 + 10  # the first reading, then each good one alone
    by_plot = own.ok("GET", "/api/readings", "viewer", params={"plot_id": plot["id"]})
    assert sorted(x["force_n"] for x in by_plot["items"]) == [60.0, 60.0, 60.0, 61, 62, 63, 64]
    by_label = own.ok("GET", "/api/readings", "viewer", params={"label_id": label_id})
    assert sorted(x["force_n"] for x in by_label["items"]) == [70.0, 71, 72, 73, 74]
