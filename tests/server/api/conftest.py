"""Fixtures of the API tests (the helpers they use are in api_support.py): the real app, its
lifespan run by a TestClient, on a real SQLite file and, where a test asks for both, on a fresh
PostgreSQL database; users of every role with their tokens; a synthetic stalk cloud and a
finished pipeline A run on it.

PostgreSQL comes from ``STALKBOT_TEST_POSTGRES_URL`` (``scripts/test.sh`` starts a cluster of the
tests' own and sets it); each app on PostgreSQL gets a database of its own, uniquely named and
dropped afterwards. Without it the PostgreSQL tests skip, except in CI (``CI=true``), where they
fail: there, a store test that did not run is a failure.

Jobs run in worker processes (the first start of one imports Open3D and the pipelines, a few
seconds), so most tests share one app per session (``api``) whose one worker starts at once;
tests read back only what they made.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from api_support import (
    BACKENDS,
    CYLINDER_FAST,
    POSTGRES_ENV,
    Api,
    open_api,
    open_backend,
    postgres_unavailable,
    stalk_cloud,
    upload,
)
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.pool import NullPool


@pytest.fixture(scope="session")
def postgres_admin() -> Iterator[Engine]:
    """An autocommit engine on the tests' PostgreSQL database (creates and drops others)."""
    url = os.environ.get(POSTGRES_ENV)
    if not url:
        postgres_unavailable(
            f"{POSTGRES_ENV} is not set (scripts/test.sh starts PostgreSQL and sets it)"
        )
    engine = create_engine(url, isolation_level="AUTOCOMMIT", poolclass=NullPool)
    try:
        with engine.connect():
            pass
    except OperationalError as exc:
        engine.dispose()
        postgres_unavailable(f"cannot connect to {POSTGRES_ENV}: {exc.orig}")
    yield engine
    engine.dispose()


@pytest.fixture(scope="session")
def fresh_postgres(postgres_admin: Engine) -> Callable[[], Any]:
    """``with fresh_postgres() as url``: a new, uniquely named database, dropped afterwards."""

    @contextmanager
    def fresh() -> Iterator[str]:
        name = f"stalkbot_test_{os.getpid()}_{uuid.uuid4().hex[:10]}"
        with postgres_admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        try:
            yield make_url(postgres_admin.url).set(database=name).render_as_string(False)
        finally:
            with postgres_admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))

    return fresh


@pytest.fixture(scope="session")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """The app most tests share (SQLite), its worker process started at once."""
    with open_api(tmp_path_factory.mktemp("api")) as shared:
        shared.app.state.jobs.warm_up()
        yield shared


@pytest.fixture(scope="module", params=BACKENDS)
def backend_api(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Api]:
    """An app of the module's own on each database in turn."""
    fresh = request.getfixturevalue("fresh_postgres") if request.param == "postgresql" else None
    with open_backend(request.param, tmp_path_factory.mktemp(request.param), fresh) as each:
        yield each


@pytest.fixture(scope="session")
def stalk_ply(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return stalk_cloud(tmp_path_factory.mktemp("clouds") / "stalk.ply")


@pytest.fixture(scope="session")
def cylinder_run(api: Api, stalk_ply: Path) -> dict[str, Any]:
    """A finished pipeline A run on the stalk cloud (camera frame, up -y)."""
    r = upload(api, stalk_ply)
    assert r.status_code == 201, r.text
    cloud_id = r.json()["id"]
    body = {"cloud_id": cloud_id, "pipeline": "cylinder", "params": CYLINDER_FAST, "up": [0, -1, 0]}
    started = api.ok("POST", "/api/runs", json=body)
    job = api.wait(started["id"])
    assert job["status"] == "done", job
    return api.ok("GET", f"/api/runs/{started['id']}", "viewer")  # type: ignore[no-any-return]
