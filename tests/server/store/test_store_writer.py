"""The readings writer: readings stored at once share a transaction, a retried request_id is
answered with the stored reading (also twice in one batch), and a reading of a plot that does
not exist fails its own request only (a 404), on a real SQLite file."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from fastapi import HTTPException
from sqlmodel import Session, func, select

from server.store.db import make_engine, migrate
from server.store.models import Plot, Reading, ReadingSource
from server.store.writer import ReadingWriter


def _reading(plot_id: int, request_id: str | None) -> Reading:
    return Reading(
        source=ReadingSource.manual,
        plot_id=plot_id,
        force_n=70.0,
        taken_by="t",
        request_id=request_id,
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
