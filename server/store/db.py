"""The database: an engine for SQLite (WAL, foreign keys on) or PostgreSQL, sessions, the
Alembic migrations applied at start-up, and which of its errors mean it is out of reach or out
of room (:func:`store_failure`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from sqlmodel import Session, create_engine

from pipeline.errors import StalkbotError

MIGRATIONS = Path(__file__).resolve().parents[1] / "migrations"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    # WAL: readers never wait for the writer; NORMAL sync is durable across application crashes
    # (a power cut may lose the last transactions, not corrupt the file).
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


def make_engine(url: str) -> Engine:
    """An engine for ``url``; a SQLite file's folder is created if missing."""
    try:
        parsed = make_url(url)
    except Exception as exc:  # SQLAlchemy raises ArgumentError for any malformed URL
        raise StalkbotError(f"DATABASE_URL {url!r} is not a database URL ({exc})") from exc
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 10})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


def alembic_config(engine: Engine) -> Any:
    """Alembic's configuration for ``engine`` (no alembic.ini needed)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["engine"] = engine
    return cfg


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade the database to ``revision`` (the newest by default)."""
    from alembic import command

    command.upgrade(alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (None before the first migration)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def sessions(engine: Engine) -> Iterator[Session]:
    """One session per request (FastAPI dependency body)."""
    with Session(engine) as session:
        yield session


_SQLITE_UNAVAILABLE = ("SQLITE_BUSY", "SQLITE_LOCKED", "SQLITE_READONLY", "SQLITE_IOERR",
                       "SQLITE_CANTOPEN", "SQLITE_PROTOCOL")  # fmt: skip
"""SQLite's errors (and their extended forms) of a file another process holds, that cannot be
written or read from the disk."""
_PG_UNAVAILABLE = ("08", "53", "57P")
"""SQLSTATE classes of a server that cannot be reached or cannot take more: connection
exceptions, insufficient resources, an administrator's or a crash's shutdown."""


def store_failure(exc: BaseException) -> tuple[int, str] | None:
    """(status, detail) when ``exc`` says the store is out of reach or out of room (503, or
    507 for a full disk); None for an operational error that is a fault of the server's own
    (a missing table), which stays a 500. Also None for anything that is not a database
    error."""
    if not isinstance(exc, OperationalError | PoolTimeout):
        return None
    orig = getattr(exc, "orig", None)
    reason = str(orig or exc).splitlines()[0] if str(orig or exc) else type(exc).__name__
    if isinstance(exc, PoolTimeout):
        return 503, f"the store is unavailable (every connection is busy); try again: {reason}"
    sqlite_name = getattr(orig, "sqlite_errorname", None)
    sqlstate = getattr(orig, "sqlstate", None)
    if sqlite_name == "SQLITE_FULL" or sqlstate == "53100":
        return 507, f"the store's disk is full; free space, then try again: {reason}"
    if sqlite_name is not None:
        unavailable = sqlite_name.startswith(_SQLITE_UNAVAILABLE)
    else:  # PostgreSQL: no SQLSTATE when the connection itself failed
        unavailable = sqlstate is None or sqlstate.startswith(_PG_UNAVAILABLE)
    if not unavailable:
        return None
    return 503, f"the store is unavailable; try again shortly: {reason}"
