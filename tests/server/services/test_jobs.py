"""The job manager (server/services/jobs.py) on a real SQLite store with real worker processes: a
worker killed mid-job, cancelling queued, running and thread jobs, a store step that fails, a submit
no pool takes, admission's bounds, and the workers' lower priority.

The jobs are :mod:`jobs_support`'s (sleeps that check their cancel token), so the tests wait on
the manager, not on the CPU. One manager with one worker serves most tests; its worker starts
once (Open3D's import, a few seconds)."""

from __future__ import annotations

import json
import os
import signal
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from jobs_support import hold, keep, niceness
from sqlalchemy import Engine
from sqlmodel import Session, select

from server.services.jobs import JobManager, TooManyJobs
from server.services.workers import WORKER_NICENESS
from server.store.db import make_engine, migrate
from server.store.jobs import FAILED_RESULTS
from server.store.models import Job, JobStatus
from server.store.users import add_user

LIVE = (JobStatus.queued, JobStatus.running)


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    engine = make_engine(f"sqlite:///{tmp_path_factory.mktemp('jobs-db') / 'stalkbot.db'}")
    migrate(engine)
    yield engine
    engine.dispose()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("jobs-data")


@pytest.fixture(scope="module")
def jobs(engine: Engine, data: Path) -> Iterator[JobManager]:
    """A manager with one worker process, started at once; bounds it never reaches."""
    manager = JobManager(engine, 1, data, max_jobs_per_user=100, max_jobs_total=100)
    manager.warm_up()
    yield manager
    manager.close()


def _user(engine: Engine) -> int:
    with Session(engine) as session:
        return int(add_user(session, f"op-{uuid.uuid4().hex[:8]}", "operator")[0].id or 0)


def _row(engine: Engine, job_id: int) -> Job:
    with Session(engine) as session:
        job = session.get(Job, job_id)
        assert job is not None
        return job


def _live_rows(engine: Engine) -> list[tuple[int, str]]:
    with Session(engine) as session:
        rows = session.exec(select(Job).where(Job.status.in_(LIVE))).all()  # type: ignore[attr-defined]
        return [(int(j.id or 0), j.status) for j in rows]


def _worker_of(jobs: JobManager, job_id: int, timeout_s: float = 60.0) -> int:
    """The pid of the worker running ``job_id``, once it started there."""
    deadline = time.monotonic() + timeout_s
    while (pid := jobs.worker_pids().get(job_id)) is None:
        assert time.monotonic() < deadline, f"job {job_id} never reached a worker"
        time.sleep(0.02)
    return pid


def _running(engine: Engine, job_id: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _row(engine, job_id).status != JobStatus.running:
        assert time.monotonic() < deadline, f"job {job_id} never started"
        time.sleep(0.02)


@pytest.mark.slow
def test_fault_worker_sigkill_fails_its_job_and_the_pool_recovers(
    jobs: JobManager, engine: Engine
) -> None:
    doomed = int(jobs.submit("hold", hold, (60.0,), keep).id or 0)
    behind = int(jobs.submit("hold", hold, (0.1,), keep).id or 0)
    pid = _worker_of(jobs, doomed)
    os.kill(pid, signal.SIGKILL)

    failed = jobs.wait(doomed, timeout_s=30)
    assert failed.status == JobStatus.failed and "signal 9" in (failed.error or ""), failed
    assert failed.error == "worker process ended: signal 9 (SIGKILL)"
    ran = jobs.wait(behind, timeout_s=60)  # in the rebuilt pool's new worker
    assert ran.status == JobStatus.done and ran.result is not None, ran
    assert ran.result["pid"] != pid
    after = jobs.wait(int(jobs.submit("hold", hold, (0.1,), keep).id or 0), timeout_s=30)
    assert after.status == JobStatus.done, after
    assert _live_rows(engine) == [] and jobs.running() == []


@pytest.mark.slow
def test_fault_worker_sigkill_restarts_the_job_running_beside_it(
    engine: Engine, data: Path
) -> None:
    # The pool ends every worker when one dies; a job in another worker did nothing wrong.
    two = JobManager(engine, 2, data, max_jobs_per_user=100, max_jobs_total=100)
    try:
        doomed = int(two.submit("hold", hold, (60.0,), keep).id or 0)
        beside = int(two.submit("hold", hold, (2.0,), keep).id or 0)
        pid, other = _worker_of(two, doomed), _worker_of(two, beside)
        os.kill(pid, signal.SIGKILL)
        assert two.wait(doomed, timeout_s=10).error == "worker process ended: signal 9 (SIGKILL)"
        ran = two.wait(beside, timeout_s=60)
        assert ran.status == JobStatus.done and ran.result is not None, ran
        assert ran.result["pid"] not in (pid, other)  # run again, in the rebuilt pool
    finally:
        two.close()
    assert _live_rows(engine) == []


def test_cancel_a_queued_process_job_it_never_starts(jobs: JobManager, engine: Engine) -> None:
    ahead = int(jobs.submit("hold", hold, (60.0,), keep).id or 0)
    _worker_of(jobs, ahead)  # the one worker is busy: the next job waits
    queued = int(jobs.submit("hold", hold, (60.0,), keep).id or 0)
    assert _row(engine, queued).status == JobStatus.queued
    assert jobs.cancel(queued)
    job = jobs.wait(queued, timeout_s=10)
    assert job.status == JobStatus.cancelled and job.started_at is None, job
    assert jobs.cancel(ahead)
    assert jobs.wait(ahead, timeout_s=10).status == JobStatus.cancelled
    assert _live_rows(engine) == []


def test_cancel_a_running_process_job_reaches_its_worker(jobs: JobManager, engine: Engine) -> None:
    job_id = int(jobs.submit("hold", hold, (60.0,), keep).id or 0)
    _worker_of(jobs, job_id)
    _running(engine, job_id)
    t0 = time.monotonic()
    assert jobs.cancel(job_id)
    job = jobs.wait(job_id, timeout_s=10)
    assert job.status == JobStatus.cancelled and job.error == "cancelled", job
    assert job.started_at is not None and time.monotonic() - t0 < 5
    assert not jobs.cancel(job_id)  # it ended: nothing here to cancel


def test_cancel_a_thread_job(jobs: JobManager, engine: Engine) -> None:
    job_id = int(jobs.submit("hold", hold, (60.0,), keep, where="thread").id or 0)
    _running(engine, job_id)
    assert jobs.cancel(job_id)
    job = jobs.wait(job_id, timeout_s=10)
    assert job.status == JobStatus.cancelled and job.started_at is not None, job


def test_fault_store_step_fails_keeps_the_result_file(
    jobs: JobManager, engine: Engine, data: Path
) -> None:
    def store(session: Session, job: Job, value: object) -> object:
        session.add(Job(kind="half a result"))  # rolled back with the rest
        raise RuntimeError("no room for the dataset rows")

    kinds_before = _kinds(engine)
    job_id = int(jobs.submit("hold", hold, (0.0,), store, where="thread").id or 0)
    job = jobs.wait(job_id, timeout_s=10)
    kept = data / FAILED_RESULTS / f"job-{job_id}.json"
    assert job.status == JobStatus.failed and job.result is None, job
    assert job.error == (
        "storing the result failed: RuntimeError: no room for the dataset rows; "
        f"its result is kept in {kept}"
    )
    assert json.loads(kept.read_text()) == {"pid": os.getpid(), "held_s": 0.0}
    assert [p.name for p in kept.parent.iterdir()] == [kept.name]  # no temporary file left
    assert _kinds(engine) == [*kinds_before, "hold"]


def _kinds(engine: Engine) -> list[str]:
    with Session(engine) as session:
        return [j.kind for j in session.exec(select(Job).order_by(Job.id)).all()]  # type: ignore[arg-type]


@pytest.mark.parametrize("where", ["process", "thread"])
def test_fault_submit_no_pool_takes_marks_its_row_failed(
    engine: Engine, data: Path, where: str
) -> None:
    closed = JobManager(engine, 1, data, max_jobs_per_user=4, max_jobs_total=16)
    closed.close()
    kind = f"late-{where}"
    with pytest.raises(RuntimeError):
        closed.submit(kind, hold, (0.0,), keep, where=where)  # type: ignore[arg-type]
    with Session(engine) as session:
        (job,) = session.exec(select(Job).where(Job.kind == kind)).all()
    assert job.status == JobStatus.failed and job.finished_at is not None, job
    assert (job.error or "").startswith("the job could not be started: RuntimeError: "), job


def test_admission_bounds_per_user_and_in_total(engine: Engine, data: Path) -> None:
    bounded = JobManager(engine, 1, data, max_jobs_per_user=2, max_jobs_total=3)
    a, b = _user(engine), _user(engine)

    def submit(user_id: int, kind: str = "hold", seconds: float = 30.0) -> int:
        job = bounded.submit(kind, hold, (seconds,), keep, where="thread", user_id=user_id)
        return int(job.id or 0)

    try:
        a1, a2 = submit(a), submit(a)
        time.sleep(0.3)  # both report progress: the refusal's Retry-After is estimated from it
        with pytest.raises(TooManyJobs) as mine:
            submit(a)
        assert mine.value.detail == (
            "you have 2 jobs queued or running (the most per user, STALKBOT_MAX_JOBS_PER_USER); "
            f"wait for one to end or cancel one: POST /api/jobs/{{id}}/cancel (yours: {a1}, {a2})"
        )
        assert abs(mine.value.retry_after_s - 30) <= 2, mine.value.retry_after_s  # 30 s holds
        b1 = submit(b)  # another user is admitted: three in all
        with pytest.raises(TooManyJobs) as everyone:
            submit(b)
        assert "the server has 3 jobs queued or running (the most in total" in (
            everyone.value.detail
        )
        moved = submit(a, kind="move", seconds=0.0)  # the robot's routines are exempt
        assert bounded.wait(moved, timeout_s=10).status == JobStatus.done

        assert bounded.cancel(a1)
        assert bounded.wait(a1, timeout_s=10).status == JobStatus.cancelled
        a3 = submit(a)  # one of a's ended: a is admitted again
        for job_id in (a2, b1, a3):
            assert bounded.cancel(job_id)
            assert bounded.wait(job_id, timeout_s=10).status == JobStatus.cancelled
    finally:
        bounded.close()
    assert _live_rows(engine) == []


def test_workers_run_at_a_lower_priority(jobs: JobManager) -> None:
    job = jobs.wait(int(jobs.submit("niceness", niceness, (), keep).id or 0), timeout_s=30)
    assert job.status == JobStatus.done and job.result is not None, job
    assert job.result["niceness"] == min(19, os.nice(0) + WORKER_NICENESS)
