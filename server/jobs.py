"""Jobs: work that runs off the event loop, reports progress, can be cancelled, and stores its
result atomically.

A job is a row of the ``job`` table and a function. Pipeline work (detection, twin generation,
captures) runs in a pool of worker processes sized to the machine; work that must stay in the
server's process (the robot's routines, which drive the one robot it owns) runs on a thread.
Either way the function is called as ``fn(*args, progress=..., cancel=...)`` with the library's
callbacks, and returns a JSON-able result. The manager, in the server's process, marks the job
running, writes its progress (coalesced to a few updates a second), and when it ends calls the
job's ``store`` with a session: whatever ``store`` adds (a run's detections, a twin's dataset
rows) is committed in the same transaction that marks the job done, so a result is all there or
not at all. A job still queued or running when the server stops (or dies) is marked failed the
next time it starts (:func:`recover`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.managers import SyncManager
from typing import Any, Literal

from sqlalchemy import Engine, update
from sqlmodel import Session, select

from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken
from server.store.models import Job, JobStatus, utcnow

log = logging.getLogger("stalkbot.jobs")

Store = Callable[[Session, Job, Any], Any]
"""Called in the server's process with the session that will mark the job done, the job and
what the function returned; returns the job's result JSON."""

WORKER_MODULES = (
    "pipeline.cylinder.detect",
    "pipeline.stalks.detect",
    "pipeline.grasp.detect",
    "pipeline.frontend.stitch",
    "pipeline.twin.generate",
)
"""Imported by every worker process when it starts, so a job does not wait for them."""

_queue: Any = None


def _exit_with_parent() -> None:
    """In a worker process (or the manager's): exit as soon as the server's process is gone, so
    a server killed mid-job leaves no processes behind (a worker would finish its job for no
    one, then wait for work forever)."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the server's end of the spawn pipe closes: it died
        os._exit(1)

    threading.Thread(target=watch, name="stalkbot-parent-watch", daemon=True).start()


def _worker_init(queue: Any) -> None:
    global _queue
    _exit_with_parent()
    _queue = queue
    from importlib import import_module

    from pipeline.o3d import open3d

    open3d()
    for name in WORKER_MODULES:
        import_module(name)


def _warm() -> int:
    time.sleep(0.2)  # long enough for the pool to start every worker, not reuse one
    return multiprocessing.current_process().pid or 0


class _Reporter:
    """Progress callback of a job: posts (job, fraction, message) at most ``rate_hz`` times a
    second, and always the last one."""

    def __init__(self, post: Callable[[int, float, str], None], job_id: int, rate_hz: float = 10):
        self.post, self.job_id, self.period = post, job_id, 1.0 / rate_hz
        self.last = 0.0

    def __call__(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self.last >= self.period or fraction >= 1.0:
            self.last = now
            self.post(self.job_id, fraction, message)


def _in_worker(fn: Callable[..., Any], job_id: int, args: tuple[Any, ...], flag: Any) -> Any:
    """A job's function in a worker process, with progress sent back through the queue."""
    _queue.put((job_id, 0.0, "started"))
    progress = _Reporter(lambda j, f, m: _queue.put((j, f, m)), job_id)
    return fn(*args, progress=progress, cancel=CancelToken(flag))


@dataclass
class _Entry:
    future: Future[Any]
    cancel: Any
    kind: str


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


class JobManager:
    """Starts jobs, tracks their progress, cancels them, stores their results."""

    def __init__(self, engine: Engine, workers: int) -> None:
        self.engine = engine
        self.workers = workers
        ctx = multiprocessing.get_context("spawn")
        self._ctx = ctx
        self._queue = ctx.Queue()
        self._manager: Any = None
        self._pool: ProcessPoolExecutor | None = None
        self._threads = ThreadPoolExecutor(max_workers=4, thread_name_prefix="stalkbot-job")
        self._entries: dict[int, _Entry] = {}
        self._lock = threading.Lock()
        self._progress: dict[int, tuple[float, str]] = {}
        self._stopping = threading.Event()
        self._local = threading.local()
        self._drain = threading.Thread(
            target=self._drain_progress, name="stalkbot-progress", daemon=True
        )
        self._drain.start()

    # -- process pool ------------------------------------------------------------------------

    def _process_pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers,
                    mp_context=self._ctx,
                    initializer=_worker_init,
                    initargs=(self._queue,),
                )
                manager = SyncManager(ctx=self._ctx)
                manager.start(_exit_with_parent)
                self._manager = manager
            return self._pool

    def warm_up(self) -> None:
        """Start every worker process now (in the background), so the first job does not wait
        for the workers' imports."""
        pool = self._process_pool()
        for _ in range(self.workers):
            pool.submit(_warm)

    # -- submitting --------------------------------------------------------------------------

    def submit(
        self,
        kind: str,
        fn: Callable[..., Any],
        args: tuple[Any, ...],
        store: Store,
        *,
        where: Literal["process", "thread"] = "process",
        params: dict[str, Any] | None = None,
        user_id: int | None = None,
        prepare: Callable[[Session, Job], None] | None = None,
    ) -> Job:
        """Queue ``fn(*args)`` as a job of ``kind``; ``prepare`` adds rows that belong to the job
        (a run's row) in the transaction that creates it. Returns the queued job."""
        with Session(self.engine) as session:
            job = Job(kind=kind, params=params, user_id=user_id)
            session.add(job)
            session.flush()
            if prepare is not None:
                prepare(session, job)
            session.commit()
            session.refresh(job)
        job_id = int(job.id)  # type: ignore[arg-type]
        if where == "process":
            pool = self._process_pool()
            flag = self._manager.Event()
            future = pool.submit(_in_worker, fn, job_id, args, flag)
        else:
            flag = threading.Event()
            future = self._threads.submit(self._in_thread, fn, job_id, args, flag)
        with self._lock:
            self._entries[job_id] = _Entry(future, flag, kind)
        future.add_done_callback(lambda f: self._finish(job_id, f, store))
        return job

    def _in_thread(
        self, fn: Callable[..., Any], job_id: int, args: tuple[Any, ...], flag: Any
    ) -> Any:
        self._post(job_id, 0.0, "started")
        progress = _Reporter(self._post, job_id)
        self._local.job_id = job_id
        try:
            return fn(*args, progress=progress, cancel=CancelToken(flag))
        finally:
            self._local.job_id = None

    def in_worker(self, fn: Callable[..., Any], args: tuple[Any, ...], cancel: CancelToken) -> Any:
        """From a thread job: run ``fn(*args)`` in a worker process as part of that job (its
        progress is the job's, ``cancel`` reaches it) and return its result. A capture drives the
        robot on its thread, then renders its frames here."""
        job_id = getattr(self._local, "job_id", None)
        if job_id is None:
            raise RuntimeError("in_worker is for a thread job's function")
        pool = self._process_pool()
        flag = self._manager.Event()
        future = pool.submit(_in_worker, fn, job_id, args, flag)
        while True:
            try:
                return future.result(timeout=0.1)
            except TimeoutError:
                if cancel.cancelled:
                    flag.set()

    # -- progress ----------------------------------------------------------------------------

    def _post(self, job_id: int, fraction: float, message: str) -> None:
        self._queue.put((job_id, fraction, message))

    def _drain_progress(self) -> None:
        while not self._stopping.is_set():
            try:
                job_id, fraction, message = self._queue.get(timeout=0.2)
            except Exception:  # queue.Empty, or the queue closed at shutdown
                self._flush()
                continue
            with self._lock:
                self._progress[job_id] = (fraction, message)
            if message == "started":
                self._mark_running(job_id)

    def _mark_running(self, job_id: int) -> None:
        with Session(self.engine) as session:
            session.exec(  # type: ignore[call-overload]
                update(Job)
                .where(Job.id == job_id, Job.status == JobStatus.queued)  # type: ignore[arg-type]
                .values(status=JobStatus.running, started_at=utcnow())
            )
            session.commit()

    def _flush(self) -> None:
        with self._lock:
            pending, self._progress = self._progress, {}
        if not pending:
            return
        with Session(self.engine) as session:
            for job_id, (fraction, message) in pending.items():
                session.exec(  # type: ignore[call-overload]
                    update(Job)
                    .where(Job.id == job_id, Job.status == JobStatus.running)  # type: ignore[arg-type]
                    .values(progress=min(1.0, max(0.0, fraction)), message=message[:200])
                )
            session.commit()

    # -- the end of a job --------------------------------------------------------------------

    def _finish(self, job_id: int, future: Future[Any], store: Store) -> None:
        with self._lock:
            self._entries.pop(job_id, None)
            self._progress.pop(job_id, None)
        status, error, value = JobStatus.done, None, None
        try:
            value = future.result()
        except (Cancelled, CancelledError):
            status, error = JobStatus.cancelled, "cancelled"
        except StalkbotError as exc:
            status, error = JobStatus.failed, str(exc)
        except Exception as exc:  # a bug, or a worker that died: the job fails, the server stays
            log.exception("job %s failed", job_id)
            status, error = JobStatus.failed, f"internal error: {type(exc).__name__}: {exc}"
        try:
            with Session(self.engine) as session:
                job = session.get(Job, job_id)
                if job is None:
                    return
                result = store(session, job, value) if status == JobStatus.done else None
                job.status, job.error, job.result = status, error, result
                job.finished_at = utcnow()
                if status == JobStatus.done:
                    job.progress, job.message = 1.0, "done"
                session.add(job)
                session.commit()
        except Exception as exc:  # storing failed: nothing of it was committed
            log.exception("storing the result of job %s failed", job_id)
            with Session(self.engine) as session:
                job = session.get(Job, job_id)
                if job is not None:
                    job.status, job.finished_at = JobStatus.failed, utcnow()
                    job.error = f"storing the result failed: {type(exc).__name__}: {exc}"
                    session.add(job)
                    session.commit()

    def cancel(self, job_id: int) -> bool:
        """Ask a queued or running job to stop; False if it is not running here."""
        with self._lock:
            entry = self._entries.get(job_id)
        if entry is None:
            return False
        if not entry.future.cancel():
            entry.cancel.set()
        return True

    def running(self) -> list[int]:
        with self._lock:
            return sorted(self._entries)

    def wait(self, job_id: int, timeout_s: float | None = None) -> Job:
        """Block until the job has ended (tests and scripts); returns its final row."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with Session(self.engine) as session:
                job = session.exec(select(Job).where(Job.id == job_id)).one()
                if job.status in (JobStatus.done, JobStatus.failed, JobStatus.cancelled):
                    return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            time.sleep(0.05)

    def close(self) -> None:
        """Cancel what still runs and stop the workers (the jobs are then marked failed)."""
        for job_id in self.running():
            self.cancel(job_id)
        self._threads.shutdown(wait=True, cancel_futures=True)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._manager is not None:
            self._manager.shutdown()
        self._stopping.set()
        self._drain.join(timeout=2)
        self._flush()
