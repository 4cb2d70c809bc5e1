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
not at all. If ``store`` fails, the job fails and what its function returned is kept as JSON in
the data folder's ``failed-results/``. A job still queued or running when the server stops (or
dies) is marked failed the next time it starts (:func:`recover`).

Admission: a submit is refused (:class:`TooManyJobs`) while its user has ``max_jobs_per_user``
jobs queued or running, or the server ``max_jobs_total``; the robot's routines
(:data:`ROBOT_KINDS`) are neither counted nor refused.

Healing: a worker process that ends under a job (killed, crashed) fails that job with its exit
status; the pool, which breaks with it, is rebuilt, and the calls it broke under without being
their cause (queued behind the worker that ended, or running beside it) are started again in
the new pool.

Long because the manager is one state machine: admission, the pool's calls, progress and a
job's end share its lock and its entries, and split across modules that lock would be too.
What runs in the worker processes is :mod:`server.services.workers`; the job rows' own reads
and writes are :mod:`server.store.jobs`.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import multiprocessing.connection
import threading
import time
from collections.abc import Callable
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import Engine
from sqlmodel import Session, select

from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken
from server.services.workers import (
    Reporter,
    call_in_worker,
    exit_with_parent,
    init_worker,
    warm,
    why_ended,
)
from server.store.db import store_failure
from server.store.jobs import first_line, keep_failed_result, mark_running, store_progress
from server.store.models import Job, JobStatus, utcnow

log = logging.getLogger("stalkbot.jobs")

Store = Callable[[Session, Job, Any], Any]
"""Called in the server's process with the session that will mark the job done, the job and
what the function returned; returns the job's result JSON."""

ROBOT_KINDS = frozenset({"move", "jog", "measure", "capture"})
"""Kinds of the robot's routines, which admission neither counts nor refuses: each drives the
one robot, which refuses a second motion while one runs (409 busy), so they cannot pile up;
and the operator must still be able to move the robot when pipeline jobs fill the bounds."""

END_RETRY_FIRST_S = 0.5
END_RETRY_MAX_S = 10.0
"""A job's end the store refused is stored again after a pause that doubles up to this (s)."""

RETRY_AFTER_S = 5
"""A refused submit's Retry-After when no job it was counted against has reported progress to
estimate its end from."""
MAX_RETRY_AFTER_S = 3600
"""The longest Retry-After a refused submit is told."""

MAX_POOL_STARTS = 3
"""How many times one call is given to a process pool: a call whose pool broke under it, though
its own worker lives (or it had none yet), is given to the rebuilt pool, this many times in
all; a pool that keeps breaking (a worker that cannot start) then fails the job."""


class TooManyJobs(Exception):
    """A submit over a bound on queued and running jobs (the user's or the server's):
    ``detail`` says which bound and what to do, ``retry_after_s`` when to try again."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.detail, self.retry_after_s = detail, retry_after_s


class WorkerEnded(Exception):
    """The worker process running a job's call ended under it (killed, crashed); the message
    is the job's error."""


@dataclass
class _PoolCall:
    """One call in the worker processes for a job (the job's function, or a part of a thread
    job: a capture's frames). ``outcome`` settles with its result or error once it returned,
    was taken back before it started, or its worker ended; ``attempt`` is the pool's future of
    its current start."""

    job_id: int
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    flag: Any
    outcome: Future[Any] = field(default_factory=Future)
    attempt: Future[Any] | None = None
    starts: int = 0


@dataclass
class _Entry:
    """A queued or running job of this manager: what admission counts; once submit has handed
    its work over, its cancel flag and how to take it back before it starts; how far it got
    (``fraction`` at ``reported_s``, ``started_s`` when it started: ``time.monotonic()``)."""

    kind: str
    user_id: int | None
    flag: Any = None
    withdraw: Callable[[], bool] | None = None
    started_s: float | None = None
    reported_s: float | None = None
    fraction: float = 0.0


def _retry_after_s(entries: list[_Entry]) -> int:
    """Seconds until the first of ``entries`` should end, from each running one's rate of
    progress so far; :data:`RETRY_AFTER_S` when none has reported any."""
    now = time.monotonic()
    left = [
        (e.reported_s - e.started_s) * (1.0 - e.fraction) / e.fraction - (now - e.reported_s)
        for e in entries
        if e.started_s is not None and e.reported_s is not None and e.fraction > 0.0
    ]
    if not left:
        return RETRY_AFTER_S
    return min(MAX_RETRY_AFTER_S, max(1, math.ceil(min(left))))


class JobManager:
    """Starts jobs (within the bounds on queued and running ones), tracks their progress,
    cancels them, stores their results, and rebuilds the process pool when a worker ends.
    ``data`` is the data folder (failed results are kept in it)."""

    def __init__(
        self,
        engine: Engine,
        workers: int,
        data: Path,
        *,
        max_jobs_per_user: int,
        max_jobs_total: int,
    ) -> None:
        self.engine = engine
        self.workers = workers
        self.data = data
        self.max_jobs_per_user = max_jobs_per_user
        self.max_jobs_total = max_jobs_total
        self._ctx = multiprocessing.get_context("spawn")
        self._queue: Any = self._ctx.Queue()
        self._manager: Any = None
        self._pids: Any = None
        self._pool: ProcessPoolExecutor | None = None
        self._threads = ThreadPoolExecutor(max_workers=4, thread_name_prefix="stalkbot-job")
        self._entries: dict[int, _Entry] = {}
        self._lock = threading.Lock()
        self._admission = threading.Lock()
        self._closed = False
        self._progress: dict[int, tuple[float, str]] = {}
        self._stopping = threading.Event()
        self._local = threading.local()
        self._drain = threading.Thread(
            target=self._drain_progress, name="stalkbot-progress", daemon=True
        )
        self._drain.start()

    # -- process pool ------------------------------------------------------------------------

    def _process_pool(self) -> ProcessPoolExecutor:
        """The pool of worker processes, built (its workers all started) on first use and after
        one broke; the manager process (cancel flags, the workers' pids) starts with the first."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the job manager has closed: the server is stopping")
            if self._manager is None:
                manager = SyncManager(ctx=self._ctx)
                manager.start(exit_with_parent)
                self._manager, self._pids = manager, manager.dict()
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers,
                    mp_context=self._ctx,
                    initializer=init_worker,
                    initargs=(self._queue,),
                )
                # Every worker at once: the pool watches only the workers it had when it last
                # woke, so a worker it starts later for a job could die unnoticed (its job
                # left running) until another result or submit wakes it; the warm calls'
                # results wake it once all are there.
                for _ in range(self.workers):
                    self._pool.submit(warm)
            return self._pool

    def _discard_pool(self, pool: ProcessPoolExecutor) -> None:
        """Forget ``pool`` (it broke): the next call builds another, with a progress queue of
        its own. A broken pool ends its workers and its own thread itself."""
        with self._lock:
            if self._pool is pool:
                self._pool = None
                # A worker killed while it wrote to the queue leaves the queue's lock taken:
                # the next pool's workers would wait on it for ever.
                self._queue = self._ctx.Queue()
                log.warning("a worker process ended; the process pool is rebuilt")

    def warm_up(self) -> None:
        """Start every worker process now (in the background), so the first job does not wait
        for the workers' imports."""
        self._process_pool()

    def worker_pids(self) -> dict[int, int]:
        """The worker process (pid) each job's call runs in, by job id; calls that have not
        reached a worker yet are absent."""
        return {} if self._pids is None else dict(self._pids.copy())

    # -- admission ---------------------------------------------------------------------------

    def admit(self, kind: str, user_id: int | None) -> None:
        """Raise :class:`TooManyJobs` if a job of ``kind`` for ``user_id`` (None: the server's
        own) would be over a bound."""
        if kind in ROBOT_KINDS:
            return
        with self._lock:
            counted = {i: e for i, e in self._entries.items() if e.kind not in ROBOT_KINDS}
        mine = {i: e for i, e in counted.items() if user_id is not None and e.user_id == user_id}
        if user_id is not None and len(mine) >= self.max_jobs_per_user:
            raise TooManyJobs(
                f"you have {len(mine)} jobs queued or running (the most per user, "
                f"STALKBOT_MAX_JOBS_PER_USER); wait for one to end or cancel one: "
                f"POST /api/jobs/{{id}}/cancel (yours: {', '.join(map(str, sorted(mine)))})",
                _retry_after_s(list(mine.values())),
            )
        if len(counted) >= self.max_jobs_total:
            raise TooManyJobs(
                f"the server has {len(counted)} jobs queued or running (the most in total, "
                f"STALKBOT_MAX_JOBS_TOTAL); try again when one has ended (Retry-After)",
                _retry_after_s(list(counted.values())),
            )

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
        (a run's row) in the transaction that creates it. Returns the queued job; raises
        :class:`TooManyJobs` (nothing is stored) when the user or the server has as many jobs
        queued or running as the bounds allow. If the job cannot be handed to a pool, its row is
        marked failed and the error raised."""
        # One submit at a time: the count admission checks includes every job admitted before.
        with self._admission:
            self.admit(kind, user_id)
            with Session(self.engine) as session:
                job = Job(kind=kind, params=params, user_id=user_id)
                session.add(job)
                session.flush()
                if prepare is not None:
                    prepare(session, job)
                session.commit()
                session.refresh(job)
            job_id = int(job.id)  # type: ignore[arg-type]
            # entered before its work is handed over: a thread job reports "started" at once
            entry = _Entry(kind, user_id)
            with self._lock:
                self._entries[job_id] = entry
            try:
                future, entry.flag, entry.withdraw = self._start(fn, job_id, args, where)
            except Exception as exc:
                with self._lock:
                    self._entries.pop(job_id, None)
                self._fail_unstarted(job_id, exc)
                raise
        future.add_done_callback(lambda f: self._finish(job_id, f, store))
        return job

    def _start(
        self,
        fn: Callable[..., Any],
        job_id: int,
        args: tuple[Any, ...],
        where: Literal["process", "thread"],
    ) -> tuple[Future[Any], Any, Callable[[], bool]]:
        """Hand a job's work to the process pool or a thread: the future that settles when it
        has ended, its cancel flag, and how to take it back before it starts."""
        if where == "process":
            self._process_pool()  # the manager the flag lives in starts with the first pool
            call = _PoolCall(job_id, fn, args, self._manager.Event())
            self._start_call(call)
            return call.outcome, call.flag, lambda: self._withdraw(call)
        flag = threading.Event()
        future = self._threads.submit(self._in_thread, fn, job_id, args, flag)
        return future, flag, future.cancel

    def _fail_unstarted(self, job_id: int, exc: Exception) -> None:
        log.error("job %s could not be started", job_id, exc_info=exc)
        with Session(self.engine) as session:
            job = session.get(Job, job_id)
            if job is not None:
                job.status, job.finished_at = JobStatus.failed, utcnow()
                job.error = f"the job could not be started: {type(exc).__name__}: {exc}"
                session.add(job)
                session.commit()

    def _start_call(self, call: _PoolCall) -> None:
        """Give ``call`` to the process pool."""
        work = (call.fn, call.job_id, call.args, call.flag, self._pids)
        pool = self._process_pool()
        try:
            attempt = pool.submit(call_in_worker, *work)
        except BrokenProcessPool:  # it broke since the last call: a rebuilt one takes this
            self._discard_pool(pool)
            pool = self._process_pool()
            attempt = pool.submit(call_in_worker, *work)
        call.attempt = attempt
        call.starts += 1
        attempt.add_done_callback(lambda f: self._settle(call, pool, f))

    def _withdraw(self, call: _PoolCall) -> bool:
        """Take ``call`` back if no worker has started it; False once one has. The pool hands
        a call to its workers' queue before a worker is free, and a call there cannot be taken
        out: it ends as cancelled now, and the worker that takes it finds its flag set and does
        not run it."""
        if call.attempt is not None and call.attempt.cancel():
            return True
        if self._pids.get(call.job_id) is not None:
            return False
        call.flag.set()
        return call.outcome.cancel()

    def _settle(self, call: _PoolCall, pool: ProcessPoolExecutor, attempt: Future[Any]) -> None:
        """The pool's future of ``call`` ended: pass its outcome on (unless the call was taken
        back); if the pool broke, fail the call with why its worker ended, or start it again in
        a rebuilt pool when its own worker lives (it ran beside the one that ended) or it had
        none yet (it was queued)."""
        try:
            if call.outcome.done():  # withdrawn while it waited in the workers' queue
                self._pids.pop(call.job_id, None)
                return
            if attempt.cancelled():
                call.outcome.cancel()
                return
            exc = attempt.exception()
            if not isinstance(exc, BrokenProcessPool):
                if exc is None:
                    call.outcome.set_result(attempt.result())
                else:
                    call.outcome.set_exception(exc)
                self._pids.pop(call.job_id, None)
                return
            self._discard_pool(pool)
            ended = self._worker_end(call.job_id, pool)
            self._pids.pop(call.job_id, None)
            if ended is not None:
                log.warning("job %s: %s", call.job_id, ended)
                call.outcome.set_exception(WorkerEnded(ended))
            elif call.flag.is_set():
                call.outcome.set_exception(Cancelled("cancelled"))
            elif call.starts >= MAX_POOL_STARTS:
                call.outcome.set_exception(
                    WorkerEnded(
                        f"worker processes ended under this job {call.starts} times (the "
                        "server's log says why)"
                    )
                )
            else:
                self._start_call(call)
        except Exception as exc:  # e.g. the manager process is gone: the job fails, not hangs
            if not call.outcome.done():
                call.outcome.set_exception(exc)

    def _worker_end(self, job_id: int, pool: ProcessPoolExecutor) -> str | None:
        """Why the worker that ran ``job_id`` in the broken ``pool`` ended; None if it is alive
        or the job had not reached a worker."""
        pid = self._pids.get(job_id)
        if pid is None:
            return None
        # The pool's own process objects have the workers' exit status (it has no public
        # view of them). A pool breaks, and calls this, before it ends the workers still
        # alive, so a worker found ended here is one that ended by itself.
        process = getattr(pool, "_processes", {}).get(pid)
        if process is None:
            return why_ended(None)
        if not multiprocessing.connection.wait([process.sentinel], timeout=0):
            return None
        process.join(timeout=1.0)  # it has ended; reaping it gives its exit status
        return why_ended(process.exitcode)

    def _in_thread(
        self, fn: Callable[..., Any], job_id: int, args: tuple[Any, ...], flag: Any
    ) -> Any:
        self._note(job_id, 0.0, "started")
        progress = Reporter(self._note, job_id)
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
        self._process_pool()
        call = _PoolCall(job_id, fn, args, self._manager.Event())
        self._start_call(call)
        while True:
            try:
                return call.outcome.result(timeout=0.1)
            except TimeoutError:
                if cancel.cancelled:
                    call.flag.set()

    # -- progress ----------------------------------------------------------------------------

    def _note(self, job_id: int, fraction: float, message: str) -> None:
        """A job's progress (from a worker through the queue, or a thread job's reporter):
        kept to be written at the next flush; ``started`` marks the job running."""
        with self._lock:
            self._progress[job_id] = (fraction, message)
            entry = self._entries.get(job_id)
            if entry is not None:
                entry.fraction = min(1.0, max(0.0, fraction))
                entry.reported_s = time.monotonic()
                if message == "started":
                    entry.started_s = entry.reported_s
        if message == "started":
            self._mark_running(job_id)

    def _drain_progress(self) -> None:
        flush_s = 0.2
        next_flush = time.monotonic() + flush_s
        while not self._stopping.is_set():
            try:
                # self._queue is read each time: a rebuilt pool has a queue of its own
                job_id, fraction, message = self._queue.get(
                    timeout=max(0.0, next_flush - time.monotonic())
                )
            except Exception:  # queue.Empty, or the queue closed at shutdown
                pass
            else:
                self._note(job_id, fraction, message)
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + flush_s

    def _mark_running(self, job_id: int) -> None:
        try:
            mark_running(self.engine, job_id)
        except Exception as exc:  # progress is a courtesy: a store that refuses it stops no job
            log.warning("job %s runs, but the store did not take it: %s", job_id, first_line(exc))

    def _flush(self) -> None:
        with self._lock:
            pending, self._progress = self._progress, {}
        if not pending:
            return
        try:
            store_progress(self.engine, pending)
        except Exception as exc:  # the next flush writes the newest progress
            log.warning("jobs' progress was not stored: %s", first_line(exc))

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
        except (StalkbotError, WorkerEnded) as exc:
            status, error = JobStatus.failed, str(exc)
        except Exception as exc:  # a bug: the job fails, the server stays
            log.exception("job %s failed", job_id)
            status, error = JobStatus.failed, f"internal error: {type(exc).__name__}: {exc}"
        self._end(job_id, status, error, value, store, END_RETRY_FIRST_S)

    def _end(
        self,
        job_id: int,
        status: JobStatus,
        error: str | None,
        value: Any,
        store: Store | None,
        retry_s: float,
    ) -> None:
        """Store how job ``job_id`` ended, with what ``store`` adds for a done job, in one
        transaction. A store out of reach or out of room is tried again later on a timer, the
        outcome kept, so no row stays running while the server does; a ``store`` step that
        fails otherwise fails the job, its result kept in a file."""
        try:
            with Session(self.engine) as session:
                job = session.get(Job, job_id)
                if job is None:
                    return
                done = status == JobStatus.done and store is not None
                result = store(session, job, value) if done else None  # type: ignore[misc]
                job.status, job.error, job.result = status, error, result
                job.finished_at = utcnow()
                if status == JobStatus.done:
                    job.progress, job.message = 1.0, "done"
                session.add(job)
                session.commit()
            return
        except Exception as exc:
            if store_failure(exc) is not None and not self._stopping.is_set():
                log.warning(
                    "job %s ended %s; its end waits for the store (again in %.1f s): %s",
                    job_id, status, retry_s, first_line(exc),
                )  # fmt: skip
                again = (job_id, status, error, value, store, min(2 * retry_s, END_RETRY_MAX_S))
                timer = threading.Timer(retry_s, self._end, args=again)
                timer.daemon = True
                timer.start()
                return
            if store is None or status != JobStatus.done:
                log.exception("the end of job %s could not be stored", job_id)
                return
            log.exception("storing the result of job %s failed", job_id)
            kept = keep_failed_result(self.data, job_id, value)
            why = f"storing the result failed: {type(exc).__name__}: {exc}; {kept}"
            self._end(job_id, JobStatus.failed, why, None, None, retry_s)

    def cancel(self, job_id: int) -> bool:
        """Ask a queued or running job to stop (one that has not started never does); False if
        it is not running here."""
        with self._lock:
            entry = self._entries.get(job_id)
        if entry is None or entry.withdraw is None:  # not here, or being handed over
            return False
        if not entry.withdraw():
            entry.flag.set()
        return True

    def running(self) -> list[int]:
        """The ids of the jobs queued or running here."""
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
        """Cancel what still runs and stop the workers; nothing can be submitted after."""
        with self._lock:
            self._closed = True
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
