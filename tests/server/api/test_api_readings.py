"""Penetrometer readings: a label or a plot link is required, a retried POST with the same
``request_id`` stores one reading, the CSV import takes good rows and reports refused lines, the
CSV export, a label with readings cannot be deleted; the Appendix E review answers 409 until
there are stalks with automated and manual readings, then its figures.

The module has an app of its own: the penetrometer review reads every stored reading."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from api_support import Api, open_api, upload

from pipeline.cloud import PointCloud, write_cloud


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
    assert r.status_code == 422 and "force_n" in r.json()["detail"]
    r = own.client.post(
        "/api/readings/import",
        files={"file": ("x.csv", b"\xff\xfe\x00bad", "text/csv")},
        headers=own.auth("labeller"),
    )
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"]

    r = own.client.get("/api/readings/export.csv", headers=own.auth("viewer"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    mine = next(row for row in rows if int(row["id"]) == taken["id"])
    assert mine["row"] == "R3" and mine["plot"] == "P12" and float(mine["force_n"]) == 71.5


def test_penetrometer_review_with_data(own: Api, cloud_id: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    for k in range(6):
        label_id = _label(own, cloud_id, 1.0 + 0.1 * k)
        truth = rng.normal(76.0, 8.0)
        readings = [{"source": "automated", "force_n": truth + rng.normal(0, 2.0)}]
        readings += [{"source": "manual", "force_n": truth + rng.normal(0, 2.0)} for _ in range(6)]
        for body in readings:
            own.ok("POST", "/api/readings", "labeller", json={"label_id": label_id, **body})
    review = own.ok("GET", "/api/review/penetrometer", "viewer")
    # the two stalks of the earlier tests have automated or manual readings, not both
    assert review["stalks"] == 6 and review["automated"] == 6 and review["manual"] == 36
    assert 60 < review["mean_manual_n"] < 95
    result = review["result"]
    assert result["margin_n"] == pytest.approx(0.15 * review["mean_manual_n"])
    assert review["equivalent"] == (result["reject_lower"] and result["reject_upper"])
    assert review["equivalent"]
