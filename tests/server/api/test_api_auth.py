"""Every route of the app, walked from ``app.routes``: without a token (401 with a reason, for an
existing id and an unknown one), with an unknown token (401), and with each role: 403 with a
reason where the role is too low, never 401/403 where it suffices. The e-stop is accepted from
every role. The table of least roles must name exactly the app's routes, so a new route cannot
slip through untested.

A request that passes the role check must not do anything lasting: JSON bodies carry a key no
request model takes (422 after the check), uploads carry no file, and routes that act without a
body (DELETE, accept, e-stop, reset, heartbeat) act on objects made for the attempt."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_support import ROLES, Api, upload
from fastapi import FastAPI
from fastapi.routing import iter_route_contexts
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from pipeline.cloud import PointCloud, write_cloud

PUBLIC = {("GET", "/api/health")}

LEAST_ROLE: dict[tuple[str, str], str] = {
    ("GET", "/api/me"): "viewer",
    ("GET", "/api/jobs"): "viewer",
    ("GET", "/api/jobs/{job_id}"): "viewer",
    ("POST", "/api/jobs/{job_id}/cancel"): "operator",
    ("POST", "/api/clouds"): "labeller",
    ("GET", "/api/clouds"): "viewer",
    ("GET", "/api/clouds/{cloud_id}"): "viewer",
    ("GET", "/api/clouds/{cloud_id}/file"): "viewer",
    ("DELETE", "/api/clouds/{cloud_id}"): "labeller",
    ("POST", "/api/datasets/twin"): "operator",
    ("POST", "/api/datasets/ingest"): "operator",
    ("GET", "/api/datasets"): "viewer",
    ("GET", "/api/datasets/{dataset_id}"): "viewer",
    ("POST", "/api/runs"): "operator",
    ("GET", "/api/runs"): "viewer",
    ("GET", "/api/runs/{run_id}"): "viewer",
    ("GET", "/api/runs/{run_id}/mcap"): "viewer",
    ("POST", "/api/runs/{run_id}/detections/{k}/accept"): "labeller",
    ("GET", "/api/pipelines"): "viewer",
    ("GET", "/api/pipelines/{name}/params"): "viewer",
    ("GET", "/api/labels"): "viewer",
    ("POST", "/api/labels"): "labeller",
    ("GET", "/api/labels/export.csv"): "viewer",
    ("GET", "/api/labels/{label_id}"): "viewer",
    ("PATCH", "/api/labels/{label_id}"): "labeller",
    ("DELETE", "/api/labels/{label_id}"): "labeller",
    ("GET", "/api/plots"): "viewer",
    ("POST", "/api/plots"): "labeller",
    ("GET", "/api/plots/{plot_id}"): "viewer",
    ("POST", "/api/readings"): "labeller",
    ("GET", "/api/readings"): "viewer",
    ("POST", "/api/readings/import"): "labeller",
    ("GET", "/api/readings/export.csv"): "viewer",
    ("GET", "/api/export/brapi"): "viewer",
    ("GET", "/api/readings/{reading_id}"): "viewer",
    ("GET", "/api/review/runs/{run_id}"): "viewer",
    ("GET", "/api/review/penetrometer"): "viewer",
    ("POST", "/api/studies"): "operator",
    ("GET", "/api/studies"): "viewer",
    ("GET", "/api/studies/{job_id}"): "viewer",
    ("GET", "/api/studies/{job_id}/best"): "viewer",
    ("POST", "/api/batches"): "operator",
    ("GET", "/api/batches"): "viewer",
    ("GET", "/api/batches/{batch_id}"): "viewer",
    ("POST", "/api/maps"): "operator",
    ("GET", "/api/maps/{job_id}"): "viewer",
    ("GET", "/api/maps/{job_id}/plot.png"): "viewer",
    ("GET", "/api/maps/{job_id}/map.csv"): "viewer",
    ("GET", "/api/robot/state"): "viewer",
    ("GET", "/api/robot/events"): "viewer",
    ("GET", "/api/robot/loop"): "viewer",
    ("GET", "/api/robot/safety"): "viewer",
    ("POST", "/api/robot/estop"): "viewer",
    ("POST", "/api/robot/reset"): "operator",
    ("POST", "/api/robot/heartbeat"): "operator",
    ("POST", "/api/robot/move"): "operator",
    ("POST", "/api/robot/measure"): "operator",
    ("POST", "/api/robot/field"): "operator",
    ("POST", "/api/robot/capture"): "operator",
    ("GET", "/api/viewer"): "viewer",
    ("POST", "/api/viewer/show"): "viewer",
    ("GET", "/api/viewer/pick"): "viewer",
    ("POST", "/api/viewer/focus"): "viewer",
    ("GET", "/api/viewer/moved"): "viewer",
    ("POST", "/api/robot/jog"): "operator",
    ("POST", "/api/runs/{run_id}/detections/{k}/reject"): "labeller",
}
"""The least role each route needs (issue 12: viewers read; labellers also write labels and
readings; operators also run jobs, move the robot and reset e-stops; anyone may e-stop)."""

WEBSOCKETS = {"/api/robot/ws"}
RANK = {role: i for i, role in enumerate(ROLES)}
NO_BODY = {
    ("POST", "/api/clouds"),  # multipart: no file, a 422
    ("POST", "/api/readings/import"),
    ("POST", "/api/datasets/ingest"),  # multipart: no file, a 422
    ("POST", "/api/robot/estop"),
    ("POST", "/api/robot/reset"),
    ("POST", "/api/robot/heartbeat"),
    ("POST", "/api/jobs/{job_id}/cancel"),  # on a finished job: a 409
    ("POST", "/api/runs/{run_id}/detections/{k}/accept"),  # a label of the run's cloud
    ("POST", "/api/runs/{run_id}/detections/{k}/reject"),
}
PROBE_BODY = {"__probe__": "a key no request model takes: 422 once the role check passes"}


def api_routes(app: FastAPI) -> tuple[set[tuple[str, str]], set[str]]:
    """The app's (method, path) pairs under /api, and its WebSocket paths."""
    http: set[tuple[str, str]] = set()
    sockets: set[str] = set()
    for route in iter_route_contexts(app.routes):
        path = route.path_format or ""  # without the id's :int, as the document has it
        if not path.startswith("/api"):
            continue  # the OpenAPI document and its viewers are public
        methods = route.methods
        if methods is None:
            sockets.add(path)
        else:
            http |= {(m, path) for m in methods if m not in ("HEAD", "OPTIONS")}
    return http, sockets


def test_the_table_names_every_route(api: Api) -> None:
    http, sockets = api_routes(api.app)
    assert http - PUBLIC - set(LEAST_ROLE) == set(), "routes missing from LEAST_ROLE"
    assert set(LEAST_ROLE) - http == set(), "LEAST_ROLE names routes the app does not have"
    assert sockets == WEBSOCKETS
    # the OpenAPI document lists the same routes
    documented = {(m.upper(), p) for p, ops in api.app.openapi()["paths"].items() for m in ops}
    assert documented == http


class Objects:
    """Fresh objects for path parameters, so an attempt that acts acts on its own."""

    def __init__(self, api: Api, run: dict[str, Any], tmp: Path) -> None:
        self.api, self.run, self.tmp = api, run, tmp
        self.n = 0

    def cloud(self) -> int:
        self.n += 1
        xyz = np.random.default_rng(self.n).uniform(-0.5, 0.5, (100, 3))
        path = write_cloud(PointCloud(xyz), self.tmp / f"auth{self.n}.ply")
        return int(upload(self.api, path).json()["id"])

    def label(self) -> int:
        body = {"cloud_id": self.run["cloud_id"], "base": [0, 0, 0], "top": [0, 0, 1]}
        return int(
            self.api.ok("POST", "/api/labels", "labeller", json={**body, "radius": 0.01})["id"]
        )

    def plot(self) -> int:
        self.n += 1
        body = {"row": "auth", "plot": f"p{self.n}"}
        return int(self.api.ok("POST", "/api/plots", "labeller", json=body)["id"])

    def reading(self) -> int:
        body = {"plot_id": self.plot(), "force_n": 50.0}
        return int(self.api.ok("POST", "/api/readings", "labeller", json=body)["id"])

    def dataset(self) -> int:
        from sqlmodel import Session

        from server.store.models import Dataset

        with Session(self.api.app.state.engine) as s:
            ds = Dataset(
                name="auth", kind="twin", path="none", profile="duo3d", frames=0, manifest_sha256=""
            )
            s.add(ds)
            s.commit()
            return int(ds.id or 0)

    def batch(self) -> int:
        from sqlmodel import Session

        from server.store.models import Batch

        with Session(self.api.app.state.engine) as s:
            batch = Batch(pipeline="cylinder", engine="local", workers=1, status="done")
            s.add(batch)
            s.commit()
            return int(batch.id or 0)

    def value(self, name: str) -> Any:
        """A value for the path parameter ``name`` that exists."""
        makers: dict[str, Callable[[], Any]] = {
            "cloud_id": self.cloud,
            "label_id": self.label,
            "plot_id": self.plot,
            "reading_id": self.reading,
            "dataset_id": self.dataset,
            "batch_id": self.batch,
            "run_id": lambda: self.run["id"],
            "job_id": lambda: self.run["id"],  # a run's job id is its run id; it is done
            "k": lambda: 0,
            "name": lambda: "cylinder",
        }
        return makers[name]()


UNKNOWN = {"k": 0, "name": "cylinder"}


def _path(template: str, values: Callable[[str], Any]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: str(values(m.group(1))), template)


def _send(api: Api, method: str, path: str, template: str, headers: dict[str, str]) -> Any:
    kw: dict[str, Any] = {"headers": headers}
    if method in ("POST", "PATCH", "PUT") and (method, template) not in NO_BODY:
        kw["json"] = PROBE_BODY
    return api.client.request(method, path, **kw)


@pytest.fixture(scope="module")
def objects(api: Api, cylinder_run: dict[str, Any], tmp_path_factory: Any) -> Objects:
    return Objects(api, cylinder_run, tmp_path_factory.mktemp("auth"))


@pytest.mark.parametrize(("method", "template"), sorted(LEAST_ROLE))
def test_every_route_checks_the_token_and_the_role(
    api: Api, objects: Objects, method: str, template: str
) -> None:
    least = LEAST_ROLE[(method, template)]
    existing = _path(template, objects.value)
    unknown = _path(template, lambda n: UNKNOWN.get(n, 999_999))
    for path in (existing, unknown):
        r = _send(api, method, path, template, {})
        assert r.status_code == 401, (method, path, r.status_code, r.text)
        assert "token" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
        r = _send(api, method, path, template, {"Authorization": "Bearer not-a-token"})
        assert r.status_code == 401 and "unknown token" in r.json()["detail"], r.text
    for role in ROLES:
        path = _path(template, objects.value)
        r = _send(api, method, path, template, api.auth(role))
        if RANK[role] < RANK[least]:
            assert r.status_code == 403, (method, path, role, r.status_code, r.text)
            assert f"is a {role}; this needs a {least} or above" in r.json()["detail"]
        else:
            assert r.status_code not in (401, 403), (method, path, role, r.status_code, r.text)
            assert r.status_code < 500, (method, path, role, r.status_code, r.text)
    if template == "/api/robot/estop":
        for role in ROLES:
            r = _send(api, method, template, template, api.auth(role))
            assert r.status_code == 200 and r.json()["state"] == "estopped", r.text
        api.ok("POST", "/api/robot/reset")


def test_the_state_websocket_needs_a_token(api: Api) -> None:
    for query in ("", "?token=not-a-token"):
        with (
            pytest.raises((WebSocketDisconnect, WebSocketDenialResponse)) as caught,
            api.client.websocket_connect(f"/api/robot/ws{query}") as ws,
        ):
            ws.receive_json()
        if isinstance(caught.value, WebSocketDisconnect):
            assert caught.value.code == 4401 and "token" in caught.value.reason
    for role in ROLES:
        with api.client.websocket_connect(f"/api/robot/ws?token={api.tokens[role]}") as ws:
            state = ws.receive_json()
        assert {"state", "q", "x_m", "t"} <= set(state)
    headers = api.auth("viewer")
    with api.client.websocket_connect("/api/robot/ws?rate_hz=20", headers=headers) as ws:
        assert "state" in ws.receive_json()
