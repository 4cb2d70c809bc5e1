"""What the API tests share: the app under test with a token per role (:class:`Api`), opening it
on SQLite or PostgreSQL, a synthetic stalk cloud, uploads, and skipping or failing without
PostgreSQL (fail in CI). The fixtures are in conftest.py."""

from __future__ import annotations

import json
import math
import os
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url
from sqlmodel import Session

from pipeline.cloud import PointCloud, write_cloud
from server.app import create_app
from server.settings import Settings
from server.store.models import Role
from server.store.users import add_user

POSTGRES_ENV = "STALKBOT_TEST_POSTGRES_URL"
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
BACKENDS = ("sqlite", "postgresql")
ROLES = tuple(r.value for r in Role)
ENDED = ("done", "failed", "cancelled")


def postgres_unavailable(reason: str) -> None:
    """Skip (locally) or fail (in CI) a test that needs PostgreSQL."""
    if IN_CI:
        pytest.fail(f"{reason}; in CI the PostgreSQL tests must run", pytrace=False)
    pytest.skip(reason)


@dataclass
class Api:
    """The app under test, its client, and a token per role."""

    app: FastAPI
    client: TestClient
    settings: Settings
    tokens: dict[str, str]
    backend: str

    def auth(self, role: str = "operator") -> dict[str, str]:
        """The Authorization header of the ``role`` user."""
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def ok(self, method: str, path: str, role: str = "operator", **kw: Any) -> Any:
        """A request that must succeed (2xx); its JSON (None for 204)."""
        r = self.client.request(method, path, headers=self.auth(role), **kw)
        assert r.is_success, (method, path, r.status_code, r.text)
        return None if r.status_code == 204 else r.json()

    def send_json(self, method: str, path: str, body: Any, role: str = "operator") -> Any:
        """``body`` as Python's json module writes it: NaN and Infinity as bare words, which
        httpx's ``json=`` refuses to send (a client may still send them)."""
        headers = {**self.auth(role), "Content-Type": "application/json"}
        return self.client.request(method, path, content=json.dumps(body), headers=headers)

    def wait(self, job_id: int, timeout_s: float = 180.0) -> dict[str, Any]:
        """Poll ``GET /api/jobs/{id}`` until the job has ended; its JSON."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.ok("GET", f"/api/jobs/{job_id}", "viewer")
            if job["status"] in ENDED:
                return job  # type: ignore[no-any-return]
            assert time.monotonic() < deadline, f"job {job_id} still {job['status']}: {job}"
            time.sleep(0.05)

    def user(self, name: str, role: str) -> str:
        """A further user's token."""
        with Session(self.app.state.engine) as session:
            return add_user(session, name, role)[1]


@contextmanager
def open_api(data: Path, database_url: str | None = None, **settings: Any) -> Iterator[Api]:
    """The app on ``database_url`` (default: SQLite in ``data``), started, with a user per role."""
    settings.setdefault("workers", 1)
    settings.setdefault("warm_workers", False)  # a test that runs jobs starts them itself
    settings.setdefault("starter_field", False)  # tests make the datasets they need
    settings.setdefault("safety_port", 0)  # any free port: apps of several tests at once
    cfg = Settings(data=data, database_url=database_url, **settings)
    app = create_app(cfg)
    with TestClient(app) as client:
        tokens = {}
        with Session(app.state.engine) as session:
            for role in ROLES:
                tokens[role] = add_user(session, f"{role}-{uuid.uuid4().hex[:6]}", role)[1]
        yield Api(app, client, cfg, tokens, make_url(cfg.database()).get_backend_name())


@contextmanager
def open_backend(backend: str, data: Path, fresh_postgres: Any, **settings: Any) -> Iterator[Api]:
    """:func:`open_api` on ``backend``: SQLite in ``data``, or a fresh PostgreSQL database."""
    if backend == "sqlite":
        with open_api(data, **settings) as api:
            yield api
    else:
        with fresh_postgres() as url, open_api(data, url, **settings) as api:
            yield api


def stalk_cloud(path: Path, seed: int = 0, *, world: bool = False) -> Path:
    """A camera-frame cloud: the near side of a 12 mm stalk (axis -y) at 0.4 m, plus clutter
    (as in tests/server/cli/test_cli_cylinder.py), written as binary PLY; with ``world`` the
    same turned so the stalk stands along +z."""
    rng = np.random.default_rng(seed)
    n = 12_000
    t = rng.uniform(-0.15, 0.15, n)
    phi = rng.uniform(math.pi * 1.15, math.pi * 1.85, n)
    xyz = np.column_stack([0.012 * np.cos(phi), t, 0.4 + 0.012 * np.sin(phi)])
    xyz = xyz + rng.normal(0, 0.0008, (n, 3))
    xyz = np.vstack([xyz, rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (3000, 3))])
    if world:  # camera -y (up) to world +z, camera z (forward) to world y
        xyz = np.column_stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]])
    return write_cloud(PointCloud(xyz, np.full(xyz.shape, 100, np.uint8)), path)


def upload(api: Api, path: Path, role: str = "labeller", name: str | None = None) -> Any:
    """``POST /api/clouds`` of the file at ``path``; the response."""
    with path.open("rb") as f:
        files = {"file": (name or path.name, f, "application/octet-stream")}
        return api.client.post("/api/clouds", files=files, headers=api.auth(role))


CYLINDER_FAST = {"repeats": 5, "max_iterations": 2000}
"""Pipeline A with fewer RANSAC repeats and iterations: the stalk is still found, faster."""


@contextmanager
def live_server(app: FastAPI) -> Iterator[str]:
    """The (already started) app served by uvicorn on a free port of 127.0.0.1, in a thread;
    its base URL. The TestClient ran the lifespan, so uvicorn runs none."""
    config = uvicorn.Config(app, host="127.0.0.1", port=0, lifespan="off", log_config=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10
        while not server.started:
            assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
            time.sleep(0.02)
        port = server.servers[0].sockets[0].getsockname()[1]
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


class Heartbeat:
    """The operator's console: a heartbeat every 0.1 s while the robot moves."""

    def __init__(self, api: Api, role: str = "operator") -> None:
        self.api, self.role, self.stop = api, role, threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while not self.stop.wait(0.1):
            self.api.client.post("/api/robot/heartbeat", headers=self.api.auth(self.role))

    def __enter__(self) -> Heartbeat:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
