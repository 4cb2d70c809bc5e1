"""Which of the store's errors the app answers as an outage (:func:`server.store.db.store_failure`),
on real errors of each kind: a SQLite file another connection holds and a PostgreSQL port
nobody listens on are 503, a full disk 507, a missing table stays the server's own fault (a
500)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import psycopg.errors
from sqlalchemy import create_engine, text
from sqlalchemy.exc import OperationalError

from server.bench.serving import free_port
from server.store.db import store_failure


def _raised(url: str, sql: str) -> OperationalError:
    """The error ``sql`` raises on ``url`` (SQLite waits no time for a lock)."""
    engine = create_engine(url, connect_args={"timeout": 0} if url.startswith("sqlite") else {})
    try:
        with engine.connect() as conn:
            conn.execute(text(sql))
    except OperationalError as exc:
        return exc
    finally:
        engine.dispose()
    raise AssertionError(f"{sql} did not fail on {url}")


def test_which_store_errors_are_an_outage(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    url = f"sqlite:///{db}"
    assert store_failure(_raised(url, "SELECT * FROM nowhere")) is None

    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        locked = _raised(url, "CREATE TABLE t (x INTEGER)")
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    code, detail = store_failure(locked) or (0, "")
    assert code == 503 and detail.startswith("the store is unavailable") and "locked" in detail

    refused = _raised(f"postgresql+psycopg://nobody@127.0.0.1:{free_port()}/none", "SELECT 1")
    code, detail = store_failure(refused) or (0, "")
    assert code == 503 and "try again" in detail and "\n" not in detail

    # PostgreSQL's disk full (SQLSTATE 53100) as psycopg raises it
    full = OperationalError("INSERT", {}, psycopg.errors.DiskFull("could not extend file"))
    code, detail = store_failure(full) or (0, "")
    assert code == 507 and "disk is full" in detail and "could not extend file" in detail
