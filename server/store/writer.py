"""Readings stored by one thread, those POSTed at once in one transaction (group commit).

A reading POST is small and frequent (a penetrometer team in a field, a script replaying a
season). Stored by each request's own thread, ten clients at once wait on SQLite's write lock in
turn (its busy handler sleeps in milliseconds) and on one commit each. Here the requests' event
loop hands each new reading to a writer thread; the writer takes every reading waiting, looks up
their ``request_id``s in one query, inserts the new ones and commits once, then answers each
request. A batch the database refuses (a label or plot that does not exist, a value PostgreSQL
cannot keep) is stored again one reading at a time, so one bad reading fails only its own
request.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlmodel import Session, select

from server.store.models import Label, Plot, Reading

log = logging.getLogger("stalkbot.store")

MAX_BATCH = 256
"""Readings per transaction at most."""


@dataclass
class _Pending:
    reading: Reading
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[tuple[Reading, bool]]


def _settle_all(settled: list[tuple[asyncio.Future[Any], Any]]) -> None:
    """On the event loop: answer each waiting request with its outcome."""
    for future, outcome in settled:
        if future.done():  # the request went away
            continue
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)


def _fresh(reading: Reading) -> Reading:
    """A copy of a reading a failed transaction held (it may keep the id it was given)."""
    return Reading(**reading.model_dump(exclude={"id"}))


class ReadingWriter:
    """The writer thread (module docstring); :meth:`store` from the event loop."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._queue: queue.SimpleQueue[_Pending | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="stalkbot-readings", daemon=True)
        self._closed = False

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Store what is queued, then stop (a later :meth:`store` raises)."""
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout=10)

    async def store(self, reading: Reading) -> tuple[Reading, bool]:
        """Store ``reading``: (the stored row, True), or (the row already stored with its
        ``request_id``, False). A label or plot that does not exist is a 404."""
        if self._closed:
            raise RuntimeError("the readings writer has stopped (the server is stopping)")
        loop = asyncio.get_running_loop()
        future: asyncio.Future[tuple[Reading, bool]] = loop.create_future()
        self._queue.put(_Pending(reading, loop, future))
        return await future

    # -- the writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        stopping = False
        while not stopping:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            while len(batch) < MAX_BATCH:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stopping = True
                    break
                batch.append(item)
            try:
                outcomes = self._write_batch(batch)
            except Exception:  # refused as a whole: each reading on its own, with its reason
                outcomes = [self._write_one(_fresh(p.reading)) for p in batch]
            # one wake-up of each event loop per batch, not one per reading: each wake-up is a
            # hand-over of the GIL between this thread and the loop's
            by_loop: dict[asyncio.AbstractEventLoop, list[tuple[asyncio.Future[Any], Any]]] = {}
            for pending, outcome in zip(batch, outcomes, strict=True):
                by_loop.setdefault(pending.loop, []).append((pending.future, outcome))
            for loop, settled in by_loop.items():
                loop.call_soon_threadsafe(_settle_all, settled)

    def _write_batch(self, batch: list[_Pending]) -> list[Any]:
        ids = [p.reading.request_id for p in batch if p.reading.request_id is not None]
        with Session(self.engine, expire_on_commit=False) as session:
            stored: dict[str, Reading] = {}
            if ids:
                query = select(Reading).where(Reading.request_id.in_(ids))  # type: ignore[union-attr]
                stored = {str(r.request_id): r for r in session.exec(query).all()}
            outcomes: list[Any] = []
            for p in batch:
                rid = p.reading.request_id
                if rid is not None and rid in stored:
                    outcomes.append((stored[rid], False))  # a retry, or twice in this batch
                    continue
                session.add(p.reading)
                if rid is not None:
                    stored[rid] = p.reading
                outcomes.append((p.reading, True))
            session.commit()
        return outcomes

    def _write_one(self, reading: Reading) -> Any:
        """One reading in a transaction of its own: the row, or the exception its request
        raises (a 404 naming the missing label or plot, the database's refusal)."""
        try:
            with Session(self.engine, expire_on_commit=False) as session:
                for table, ident, what in ((Label, reading.label_id, "label"),
                                           (Plot, reading.plot_id, "plot")):  # fmt: skip
                    if ident is not None and session.get(table, ident) is None:
                        return HTTPException(
                            status.HTTP_404_NOT_FOUND, f"{what} {ident} does not exist"
                        )
                found = self._stored(session, reading.request_id)
                if found is not None:
                    return (found, False)
                session.add(reading)
                try:
                    session.commit()
                except IntegrityError:  # the same request_id, committed meanwhile
                    session.rollback()
                    found = self._stored(session, reading.request_id)
                    if found is None:
                        raise
                    return (found, False)
                return (reading, True)
        except DBAPIError as exc:  # e.g. a NUL character PostgreSQL cannot keep: the app's 422
            return exc
        except Exception as exc:  # a bug: this request fails, the writer goes on
            log.exception("storing a reading failed")
            return exc

    @staticmethod
    def _stored(session: Session, request_id: str | None) -> Reading | None:
        if request_id is None:
            return None
        return session.exec(select(Reading).where(Reading.request_id == request_id)).first()
