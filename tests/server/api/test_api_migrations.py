"""Migrations on SQLite and PostgreSQL: an empty database upgrades to head and then matches the
models exactly (Alembic's own comparison finds nothing); a database at 0001 holding rows made
with SQL upgrades to head without losing them, and the app serves them; head downgrades to 0001
and upgrades again with the rows intact."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from api_support import BACKENDS, open_api
from sqlalchemy import Engine, inspect, text
from sqlmodel import SQLModel

import server.store.models  # noqa: F401  (every table on SQLModel.metadata)
from server.store.db import alembic_config, current_revision, make_engine, migrate


@pytest.fixture(params=BACKENDS)
def database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, str]]:
    """An empty database on each backend: (backend, URL)."""
    if request.param == "sqlite":
        yield "sqlite", f"sqlite:///{tmp_path / 'empty.db'}"
    else:
        with request.getfixturevalue("fresh_postgres")() as url:
            yield "postgresql", url


def _head(engine: Engine) -> str:
    head = ScriptDirectory.from_config(alembic_config(engine)).get_current_head()
    assert head is not None
    return head


def test_an_empty_database_upgrades_to_the_models(database: tuple[str, str]) -> None:
    _, url = database
    engine = make_engine(url)
    try:
        assert current_revision(engine) is None
        migrate(engine)
        assert current_revision(engine) == _head(engine)
        tables = set(inspect(engine).get_table_names())
        assert set(SQLModel.metadata.tables) <= tables
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, SQLModel.metadata) == []
        migrate(engine)  # again: nothing to do
        assert current_revision(engine) == _head(engine)
    finally:
        engine.dispose()


LEGACY_TOKEN = "a-token-from-before-0002"


def _rows_at_0001(engine: Engine, backend: str) -> None:
    """A user, a plot, a cloud, a done run with a detection, a label and two readings, written
    with SQL against the 0001 schema."""
    when = "'2026-06-01 10:00:00+00'" if backend == "postgresql" else "'2026-06-01 10:00:00'"
    digest = hashlib.sha256(LEGACY_TOKEN.encode()).hexdigest()
    statements = [
        f'INSERT INTO "user" (id, name, role, token_hash, created_at) '
        f"VALUES (1, 'ana', 'operator', '{digest}', {when})",
        f"INSERT INTO plot (id, row, plot, accession, created_at) "
        f"VALUES (1, 'R1', 'P1', 'PI 533', {when})",
        "INSERT INTO cloud (id, name, path, format, points, sha256, size_bytes, has_rgb, "
        "has_normals, bounds_min, bounds_max, user_id, created_at) VALUES (1, 'old.ply', "
        f"'clouds/old.ply', 'ply', 10, '{'0' * 64}', 100, true, false, '[0, 0, 0]', "
        f"'[1, 1, 1]', 1, {when})",
        "INSERT INTO job (id, kind, status, progress, message, params, result, user_id, "
        "created_at, finished_at) VALUES (1, 'run', 'done', 1.0, 'done', "
        '\'{"pipeline": "cylinder"}\', \'{"pipeline": "cylinder", "stalks": [{"base": '
        '[0, 0, 0], "top": [0, 0, 1], "radius": 0.01, "score": 0.9}], "grasp_points": '
        f'[], "target": 0, "timings_s": {{"load": 0.1}}, "params": {{}}}}\', 1, {when}, '
        f"{when})",
        "INSERT INTO run (id, pipeline, params, cloud_id, timings_s) "
        "VALUES (1, 'cylinder', '{}', 1, '{\"load\": 0.1}')",
        "INSERT INTO detection (id, run_id, k, base, top, radius_m, score) "
        "VALUES (1, 1, 0, '[0, 0, 0]', '[0, 0, 1]', 0.01, 0.9)",
        "INSERT INTO label (id, cloud_id, base, top, radius_m, status, plot_id, detection_id, "
        f"author_id, created_at, updated_at) VALUES (1, 1, '[0, 0, 0]', '[0, 0, 1]', 0.01, "
        f"'accepted', 1, 1, 1, {when}, {when})",
        "INSERT INTO reading (id, source, force_n, diameter_m, label_id, plot_id, "
        "force_trace_n, trace_t_s, notes, taken_by, taken_at, user_id) VALUES (1, 'automated', "
        f"80.5, 0.021, 1, 1, '[0, 80.5]', '[0, 0.5]', 'old', 'ana', {when}, 1)",
        "INSERT INTO reading (id, source, force_n, plot_id, notes, taken_by, taken_at) "
        f"VALUES (2, 'manual', 78.0, 1, '', 'ben', {when})",
    ]
    with engine.begin() as conn:
        for sql in statements:
            conn.execute(text(sql))
        if backend == "postgresql":  # explicit ids: move the sequences past them
            for table in ("user", "plot", "cloud", "job", "detection", "label", "reading"):
                conn.execute(
                    text(f"SELECT setval(pg_get_serial_sequence('\"{table}\"', 'id'), 10)")
                )


def _counts(engine: Engine) -> dict[str, Any]:
    with engine.connect() as conn:
        return {
            t: conn.execute(text(f'SELECT count(*) FROM "{t}"')).scalar_one()
            for t in ("user", "plot", "cloud", "job", "run", "detection", "label", "reading")
        }


def test_a_0001_database_with_rows_upgrades_and_round_trips(
    database: tuple[str, str], tmp_path: Path
) -> None:
    backend, url = database
    engine = make_engine(url)
    try:
        migrate(engine, "0001")
        assert current_revision(engine) == "0001"
        _rows_at_0001(engine, backend)
        before = _counts(engine)
        assert before["reading"] == 2 and before["detection"] == 1

        migrate(engine)
        assert current_revision(engine) == _head(engine)
        assert _counts(engine) == before
        with engine.connect() as conn:
            ids = conn.execute(text("SELECT request_id FROM reading ORDER BY id")).scalars().all()
        assert ids == [None, None]

        command.downgrade(alembic_config(engine), "0001")
        assert current_revision(engine) == "0001"
        assert _counts(engine) == before
        assert "request_id" not in {c["name"] for c in inspect(engine).get_columns("reading")}
        migrate(engine)
        assert current_revision(engine) == _head(engine)
        assert _counts(engine) == before
    finally:
        engine.dispose()

    # the app starts on it and serves the old rows; the old token still works
    _serve_old_rows(url, tmp_path)


def _serve_old_rows(url: str, tmp_path: Path) -> None:
    with open_api(tmp_path / "served", url) as api:
        headers = {"Authorization": f"Bearer {LEGACY_TOKEN}"}
        me = api.client.get("/api/me", headers=headers).json()
        assert me["name"] == "ana" and me["role"] == "operator"
        reading = api.client.get("/api/readings/1", headers=headers).json()
        assert reading["force_n"] == 80.5 and reading["force_trace_n"] == [0, 80.5]
        assert reading["taken_at"].startswith("2026-06-01T10:00:00")
        assert reading["request_id"] is None
        run = api.client.get("/api/runs/1", headers=headers).json()
        assert run["status"] == "done" and run["result"]["stalks"][0]["radius"] == 0.01
        label = api.client.get("/api/labels/1", headers=headers).json()
        assert label["status"] == "accepted" and label["author"] == "ana"
        plot = api.client.get("/api/plots/1", headers=headers).json()
        assert plot["accession"] == "PI 533"
        # new rows get ids past the old ones, and the new column works
        new = api.client.post(
            "/api/readings",
            json={"plot_id": 1, "force_n": 70.0, "request_id": "after-upgrade"},
            headers=headers,
        )
        assert new.status_code == 201 and new.json()["id"] > 2, new.text
