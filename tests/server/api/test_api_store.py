"""The store on SQLite and on PostgreSQL: the same CRUD walk through the API on each (plots,
clouds, labels, readings with traces and time zones, a run with its detections, exports), and
10 clients x 100 readings at once through a real server, some retried with the same
``request_id`` and some sent by two clients at the same moment: all stored, none twice."""

from __future__ import annotations

import csv
import io
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
from api_support import CYLINDER_FAST, Api, live_server, stalk_cloud, upload

from pipeline.cloud import PointCloud, write_cloud


def test_crud_walk(backend_api: Api, tmp_path: Path) -> None:
    api = backend_api
    # plots
    plot = api.ok("POST", "/api/plots", "labeller", json={"row": "R1", "plot": "P1"})
    api.ok("POST", "/api/plots", "labeller", json={"row": "R1", "plot": "P2", "accession": "A7"})
    r = api.client.post("/api/plots", json={"row": "R1", "plot": "P1"}, headers=api.auth())
    assert r.status_code == 409
    plots = api.ok("GET", "/api/plots", "viewer")
    assert [p["plot"] for p in plots["items"]] == ["P1", "P2"] and plots["total"] == 2
    assert api.ok("GET", f"/api/plots/{plot['id']}", "viewer") == {**plot, "accession": None}
    page = api.ok("GET", "/api/plots", "viewer", params={"limit": 1, "offset": 1})
    assert [p["plot"] for p in page["items"]] == ["P2"] and page["total"] == 2

    # clouds
    xyz = np.random.default_rng(0).uniform(-1, 1, (400, 3))
    small = upload(api, write_cloud(PointCloud(xyz), tmp_path / "a.pcd")).json()
    assert small["points"] == 400
    assert api.ok("GET", f"/api/clouds/{small['id']}", "viewer")["format"] == "pcd"
    stalk = upload(api, stalk_cloud(tmp_path / "s.ply", world=True)).json()
    assert api.ok("GET", "/api/clouds", "viewer")["total"] == 2

    # labels
    body = {"cloud_id": small["id"], "base": [0, 0, 0], "top": [0, 0, 1], "radius": 0.01}
    label = api.ok("POST", "/api/labels", "labeller", json={**body, "plot_id": plot["id"]})
    changed = api.ok("PATCH", f"/api/labels/{label['id']}", "labeller", json={"status": "rejected"})
    assert changed["status"] == "rejected" and changed["plot_id"] == plot["id"]
    unfiled = api.ok("PATCH", f"/api/labels/{label['id']}", "labeller", json={"plot_id": None})
    assert unfiled["plot_id"] is None
    spare = api.ok("POST", "/api/labels", "labeller", json=body)
    assert api.client.delete(f"/api/labels/{spare['id']}", headers=api.auth()).status_code == 204
    assert api.ok("GET", "/api/labels", "viewer", params={"cloud_id": small["id"]})["total"] == 1

    # readings: trace, a time zone kept as the same instant, idempotency
    reading = {
        "label_id": label["id"],
        "source": "automated",
        "force_n": 80.25,
        "diameter_m": 0.0215,
        "force_trace_n": [0.0, 80.25],
        "trace_t_s": [0.0, 0.5],
        "taken_at": "2026-06-01T12:00:00+02:00",
        "request_id": "walk-1",
    }
    made = api.ok("POST", "/api/readings", "labeller", json=reading)
    assert made["taken_at"].startswith("2026-06-01T10:00:00")
    again = api.client.post("/api/readings", json=reading, headers=api.auth("labeller"))
    assert again.status_code == 200 and again.json()["id"] == made["id"]
    detail = api.ok("GET", f"/api/readings/{made['id']}", "viewer")
    assert detail["force_trace_n"] == [0.0, 80.25] and detail["diameter_m"] == 0.0215
    api.ok("POST", "/api/readings", "labeller", json={"plot_id": plot["id"], "force_n": 70.0})
    assert api.ok("GET", "/api/readings", "viewer", params={"source": "manual"})["total"] == 1
    exported = api.client.get("/api/readings/export.csv", headers=api.auth("viewer")).text
    rows = list(csv.DictReader(io.StringIO(exported)))
    assert [float(r["force_n"]) for r in rows] == [80.25, 70.0]

    # a run: its job, result and detections stored in one go; a detection accepted
    run_body = {"cloud_id": stalk["id"], "pipeline": "cylinder", "params": CYLINDER_FAST}
    run_id = api.ok("POST", "/api/runs", json=run_body)["id"]
    assert api.wait(run_id)["status"] == "done"
    run = api.ok("GET", f"/api/runs/{run_id}", "viewer")
    assert run["result"]["stalks"] and run["timings_s"]["ransac"] > 0
    accepted = api.ok("POST", f"/api/runs/{run_id}/detections/0/accept", "labeller")
    assert accepted["detection_id"] is not None
    review = api.ok("GET", f"/api/review/runs/{run_id}", "viewer")
    assert review["stalks"]["scores"]["tp"] == 1
    jobs = api.ok("GET", "/api/jobs", "viewer", params={"kind": "run", "status": "done"})
    assert [j["id"] for j in jobs["items"]] == [run_id]

    # soft-deleted clouds stay out of lists, their labels stay
    assert api.client.delete(f"/api/clouds/{small['id']}", headers=api.auth()).status_code == 204
    assert api.ok("GET", "/api/clouds", "viewer")["total"] == 1
    assert api.ok("GET", f"/api/labels/{label['id']}", "viewer")["cloud_id"] == small["id"]


CLIENTS = 10
READINGS = 100
RETRY_EVERY = 10
SHARED = 10
"""Per pair of clients, this many request ids both send at the same moment."""


@pytest.mark.slow
def test_ten_clients_post_readings_at_once(backend_api: Api) -> None:
    api = backend_api
    plot_id = api.ok("POST", "/api/plots", "labeller", json={"row": "C", "plot": "1"})["id"]
    tokens = [api.user(f"tablet-{api.backend}-{i}", "labeller") for i in range(CLIENTS)]
    answers: list[list[tuple[str, int, int]]] = [[] for _ in range(CLIENTS)]
    errors: list[str] = []
    start = threading.Barrier(CLIENTS)
    pairs = [threading.Barrier(2) for _ in range(CLIENTS // 2)]

    def client(i: int, url: str) -> None:
        headers = {"Authorization": f"Bearer {tokens[i]}"}
        with httpx.Client(base_url=url, headers=headers, timeout=60) as http:

            def post(request_id: str) -> None:
                body = {"plot_id": plot_id, "force_n": 50.0 + i, "request_id": request_id}
                r = http.post("/api/readings", json=body)
                if r.status_code not in (200, 201):
                    errors.append(f"{request_id}: {r.status_code} {r.text}")
                    return
                answers[i].append((request_id, r.status_code, r.json()["id"]))

            start.wait()
            for j in range(READINGS):
                post(f"{api.backend}-c{i}-{j}")
                if j % RETRY_EVERY == 0:  # the answer was lost: the tablet sends it again
                    post(f"{api.backend}-c{i}-{j}")
                if j < SHARED:  # two tablets send the same reading at the same moment
                    pairs[i // 2].wait()
                    post(f"{api.backend}-pair{i // 2}-{j}")

    with live_server(api.app) as url:
        threads = [threading.Thread(target=client, args=(i, url)) for i in range(CLIENTS)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        elapsed = time.perf_counter() - t0
    assert not errors, errors[:5]
    sent = sum(len(a) for a in answers)
    print(f"{api.backend}: {sent} POSTs from {CLIENTS} clients in {elapsed:.2f} s")

    unique = CLIENTS * READINGS + (CLIENTS // 2) * SHARED
    stored = api.ok("GET", "/api/readings", "viewer", params={"plot_id": plot_id, "limit": 1000})
    total = stored["total"]
    items = stored["items"]
    offset = len(items)
    while offset < total:
        params = {"plot_id": plot_id, "limit": 1000, "offset": offset}
        more = api.ok("GET", "/api/readings", "viewer", params=params)
        items += more["items"]
        offset += len(more["items"])
    assert total == unique, (total, unique)
    by_request = Counter(r["request_id"] for r in items)
    assert len(by_request) == unique and max(by_request.values()) == 1
    # every answer for one request id named the one stored reading; exactly one was a 201
    ids: dict[str, set[int]] = {}
    created: Counter[str] = Counter()
    for request_id, status, reading_id in (a for per in answers for a in per):
        ids.setdefault(request_id, set()).add(reading_id)
        created[request_id] += status == 201
    assert all(len(v) == 1 for v in ids.values())
    assert set(created.values()) == {1}
    stored_ids = {r["request_id"]: r["id"] for r in items}
    assert all(stored_ids[k] == next(iter(v)) for k, v in ids.items())


def test_values_a_database_cannot_keep_are_refused(backend_api: Api, tmp_path: Path) -> None:
    """NUL characters and over-long names (PostgreSQL refuses them, SQLite keeps them), and ids
    past the store's integer: a 4xx either way, never a 500, and nothing half-stored."""
    api = backend_api
    keeps = api.backend == "sqlite"
    before = api.ok("GET", "/api/clouds", "viewer")["total"]
    r = api.client.post("/api/plots", json={"row": "a\u0000b", "plot": "1"}, headers=api.auth())
    assert r.status_code == (201 if keeps else 422), r.text
    if not keeps:
        assert [e["loc"] for e in r.json()["detail"]] == [["body"]], r.text
        assert "NUL" in r.json()["detail"][0]["msg"], r.text
    xyz = np.random.default_rng(2).uniform(size=(50, 3))
    path = write_cloud(PointCloud(xyz), tmp_path / "n.ply")
    r = upload(api, path, name="n" * 300 + ".ply")
    assert r.status_code == (201 if keeps else 422), r.text
    stored = 1 if keeps else 0
    assert api.ok("GET", "/api/clouds", "viewer")["total"] == before + stored
    assert len(list((api.settings.data / "clouds").glob("*.ply"))) == before + stored
    for path in ("/api/clouds/2147483648", "/api/labels?cloud_id=99999999999999999999"):
        r = api.client.get(path, headers=api.auth())
        assert r.status_code == 422 and "2147483647" in r.text, r.text
