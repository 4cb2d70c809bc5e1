"""The readings writer, on a real SQLite file: readings stored at once share a transaction
(counted with SQLAlchemy's commit event on the real engine), a retried request_id is answered
with the stored reading (also twice in one batch), and a batch the database refuses is stored
again one reading at a time, so each request gets its own outcome (a 404 for a plot or label
that does not exist, the database's error for another refusal)."""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi import HTTPException
from sqlalchemy import Engine, event
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, func, select

from server.store.db import make_engine, migrate
from server.store.models import Plot, Reading, ReadingSource
from server.store.writer import MAX_BATCH, ReadingWriter


def _reading(plot_id: int, request_id: str | None, force_n: float = 70.0, **kw: Any) -> Reading:
    return Reading(
        source=ReadingSource.manual,
        plot_id=plot_id,
        force_n=force_n,
        taken_by="t",
        request_id=request_id,
        **kw,
    )


def test_a_batch_with_retries_and_a_missing_plot(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'store.db'}")
    migrate(engine)
    with Session(engine) as session:
        plot = Plot(row="R1", plot="P1")
        session.add(plot)
        session.commit()
        plot_id = int(plot.id or 0)
    writer = ReadingWriter(engine)
    writer.start()

    async def post_all() -> list[object]:
        jobs = [writer.store(_reading(plot_id, f"r{i}")) for i in range(20)]
        jobs += [writer.store(_reading(plot_id, "r3"))]  # a retry in the same burst
        jobs += [writer.store(_reading(plot_id + 99, "bad"))]
        jobs += [writer.store(_reading(plot_id, None)) for _ in range(5)]
        return await asyncio.gather(*jobs, return_exceptions=True)

    try:
        outcomes = asyncio.run(post_all())
        again = asyncio.run(writer.store(_reading(plot_id, "r7")))
    finally:
        writer.close()
    stored = outcomes[:20] + outcomes[22:]
    assert all(isinstance(o, tuple) and o[1] for o in stored), outcomes
    retry = outcomes[20]
    assert isinstance(retry, tuple) and retry[1] is False and retry[0].request_id == "r3"
    assert retry[0].id == outcomes[3][0].id  # type: ignore[index]
    bad = outcomes[21]
    assert isinstance(bad, HTTPException) and bad.status_code == 404
    assert f"plot {plot_id + 99} does not exist" in bad.detail
    assert again[1] is False and again[0].id == outcomes[7][0].id  # type: ignore[index]
    with Session(engine) as session:
        assert session.exec(select(func.count()).select_from(Reading)).one() == 25
        ids = [r.id for r in session.exec(select(Reading)).all()]
    assert len(set(ids)) == 25
    with pytest.raises(RuntimeError, match="stopped"):  # closed: nothing is stored any more
        asyncio.run(writer.store(_reading(plot_id, None)))
    engine.dispose()


@contextmanager
def counting_commits(engine: Engine) -> Iterator[list[int]]:
    """The number of transactions committed on ``engine`` meanwhile (a list of one, filled in
    as they happen): SQLAlchemy's own commit event, on the real engine."""
    count = [0]

    def on_commit(_conn: object) -> None:
        count[0] += 1

    event.listen(engine, "commit", on_commit)
    try:
        yield count
    finally:
        event.remove(engine, "commit", on_commit)


@pytest.fixture
def store_db(tmp_path: Path) -> Iterator[tuple[Engine, Path, int]]:
    """A migrated SQLite file with one plot: (engine, file, plot id)."""
    path = tmp_path / "store.db"
    engine = make_engine(f"sqlite:///{path}")
    migrate(engine)
    with Session(engine) as session:
        plot = Plot(row="R1", plot="P1")
        session.add(plot)
        session.commit()
        plot_id = int(plot.id or 0)
    yield engine, path, plot_id
    engine.dispose()


def _stored_forces(engine: Engine) -> list[float]:
    with Session(engine) as session:
        return sorted(float(r.force_n or 0) for r in session.exec(select(Reading)).all())


@pytest.mark.parametrize("n", [40, MAX_BATCH + 5])
def test_readings_waiting_together_are_one_commit_per_batch(
    store_db: tuple[Engine, Path, int], n: int
) -> None:
    """``n`` requests waiting when the writer starts: committed in ceil(n / MAX_BATCH)
    transactions (one for 40, two for MAX_BATCH + 5), each request answered with its own row."""
    engine, _, plot_id = store_db
    writer = ReadingWriter(engine)

    async def post_all() -> list[tuple[Reading, bool]]:
        jobs = [
            asyncio.ensure_future(writer.store(_reading(plot_id, f"r{i}", i))) for i in range(n)
        ]
        await asyncio.sleep(0)  # every request has handed over its reading and waits
        writer.start()
        return await asyncio.gather(*jobs)

    with counting_commits(engine) as commits:
        try:
            outcomes = asyncio.run(post_all())
        finally:
            writer.close()
    assert commits[0] == -(-n // MAX_BATCH)
    assert [(o[0].force_n, o[0].request_id, o[1]) for o in outcomes] == [
        (float(i), f"r{i}", True) for i in range(n)
    ]
    assert len({o[0].id for o in outcomes}) == n
    assert _stored_forces(engine) == [float(i) for i in range(n)]


def test_readings_arriving_during_a_commit_share_the_next(
    store_db: tuple[Engine, Path, int],
) -> None:
    """The writer running and SQLite's write lock held by another connection (a slow commit):
    30 concurrent requests are stored in at most two transactions (the ones the writer took
    first, then all the others), where one each would be 30."""
    engine, path, plot_id = store_db
    writer = ReadingWriter(engine)
    writer.start()
    n = 30
    holder = sqlite3.connect(path, isolation_level=None)

    async def post_all() -> list[tuple[Reading, bool]]:
        holder.execute("BEGIN IMMEDIATE")  # the writer's INSERT waits (busy_timeout 10 s)
        jobs = [asyncio.ensure_future(writer.store(_reading(plot_id, None, i))) for i in range(n)]
        await asyncio.sleep(0)  # all 30 readings are with the writer
        await asyncio.sleep(0.05)  # and it has taken some of them into a transaction
        holder.execute("ROLLBACK")
        return await asyncio.gather(*jobs)

    with counting_commits(engine) as commits:
        try:
            outcomes = asyncio.run(post_all())
        finally:
            writer.close()
            holder.close()
    assert 1 <= commits[0] <= 2, commits
    assert [o[0].force_n for o in outcomes] == [float(i) for i in range(n)]
    assert all(o[1] for o in outcomes)
    assert _stored_forces(engine) == [float(i) for i in range(n)]


def test_a_refused_batch_answers_each_request_with_its_own_outcome(
    store_db: tuple[Engine, Path, int],
) -> None:
    """One batch holding good readings, a retry of one of them, a missing plot, a missing label
    and a user that does not exist (a foreign key the writer does not look up, so SQLite itself
    refuses it): the batch is refused as a whole, then each reading is stored alone. The good
    ones are stored, the retry gets the first's row, the missing plot and label are 404s naming
    them, the refused user is the database's error; nothing else was stored."""
    engine, _, plot_id = store_db
    writer = ReadingWriter(engine)
    sent = [_reading(plot_id, f"g{i}", float(i)) for i in range(4)]
    sent.append(_reading(plot_id, "g1", 99.0))  # 4: a retry of 1, in the same batch
    sent.append(_reading(plot_id + 99, "no-plot", 5.0))  # 5
    sent.append(Reading(source=ReadingSource.manual, label_id=4242, force_n=6.0, taken_by="t"))
    sent.append(_reading(plot_id, "no-user", 7.0, user_id=777))  # 7
    sent.append(_reading(plot_id, None, 8.0))  # 8

    async def post_all() -> list[object]:
        jobs = [asyncio.ensure_future(writer.store(r)) for r in sent]
        await asyncio.sleep(0)
        writer.start()
        return await asyncio.gather(*jobs, return_exceptions=True)

    with counting_commits(engine) as commits:
        try:
            outcomes = asyncio.run(post_all())
        finally:
            writer.close()
    good = [outcomes[i] for i in (0, 1, 2, 3, 8)]
    assert all(isinstance(o, tuple) and o[1] is True for o in good), outcomes
    assert [o[0].force_n for o in good] == [0.0, 1.0, 2.0, 3.0, 8.0]  # type: ignore[index]
    retry = outcomes[4]
    assert isinstance(retry, tuple) and retry[1] is False
    assert retry[0].id == good[1][0].id and retry[0].force_n == 1.0  # type: ignore[index]
    for i, words in ((5, f"plot {plot_id + 99} does not exist"), (6, "label 4242 does not exist")):
        assert isinstance(outcomes[i], HTTPException), outcomes[i]
        assert outcomes[i].status_code == 404 and outcomes[i].detail == words  # type: ignore[union-attr]
    assert isinstance(outcomes[7], IntegrityError), outcomes[7]
    assert "FOREIGN KEY" in str(outcomes[7])
    assert _stored_forces(engine) == [0.0, 1.0, 2.0, 3.0, 8.0]
    assert commits[0] == 5  # the refused batch committed nothing; each good reading alone
