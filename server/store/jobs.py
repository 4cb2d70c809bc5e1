"""A job's rows: jobs left behind by a previous server process failed at start-up, a job marked
running, progress written, and the result of a job whose ``store`` step failed kept as a file."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, update
from sqlmodel import Session

from pipeline.cloud import atomic_write
from server.store.models import Job, JobStatus, utcnow

log = logging.getLogger("stalkbot.jobs")

FAILED_RESULTS = "failed-results"
"""The data folder's subfolder where a job whose ``store`` failed keeps what its function
returned, as ``job-<id>.json``."""


def recover(engine: Engine) -> int:
    """Mark every job left queued or running by a previous server process as failed; returns
    how many."""
    with Session(engine) as session:
        res = session.exec(  # type: ignore[call-overload]
            update(Job)
            .where(Job.status.in_([JobStatus.queued, JobStatus.running]))  # type: ignore[attr-defined]
            .values(
                status=JobStatus.failed,
                error="the server stopped while this job was queued or running; start it again",
                finished_at=utcnow(),
            )
        )
        session.commit()
        return int(res.rowcount or 0)


def mark_running(engine: Engine, job_id: int) -> None:
    """Mark job ``job_id`` running, if it is still queued."""
    with Session(engine) as session:
        session.exec(  # type: ignore[call-overload]
            update(Job)
            .where(Job.id == job_id, Job.status == JobStatus.queued)  # type: ignore[arg-type]
            .values(status=JobStatus.running, started_at=utcnow())
        )
        session.commit()


def store_progress(engine: Engine, pending: dict[int, tuple[float, str]]) -> None:
    """Write each running job's progress ``(fraction, message)`` in one transaction."""
    with Session(engine) as session:
        for job_id, (fraction, message) in pending.items():
            session.exec(  # type: ignore[call-overload]
                update(Job)
                .where(Job.id == job_id, Job.status == JobStatus.running)  # type: ignore[arg-type]
                .values(progress=min(1.0, max(0.0, fraction)), message=message[:200])
            )
        session.commit()


def keep_failed_result(data: Path, job_id: int, value: Any) -> str:
    """Write what job ``job_id``'s function returned (its ``store`` failed) to
    ``failed-results/job-<id>.json`` in the data folder, for inspection; says where, or
    why it could not."""
    path = data / FAILED_RESULTS / f"job-{job_id}.json"
    try:
        text = json.dumps(value, indent=1, default=repr)  # repr: nothing stops the file
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as f:
            f.write(text.encode())
    except Exception as exc:  # a full disk, or a value json cannot write (a cycle)
        log.exception("the result of job %s could not be kept", job_id)
        return f"its result could not be kept: {type(exc).__name__}: {exc}"
    return f"its result is kept in {path}"


def first_line(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", None) or exc)
    return text.splitlines()[0] if text else type(exc).__name__
