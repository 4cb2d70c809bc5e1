"""The worker processes' side of the jobs: what each pool process runs when it starts (it
exits with the server, lowers its priority and imports the pipelines) and around each call
(the cancel flag, its pid, progress sent back through the queue)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

from pipeline.errors import Cancelled
from pipeline.progress import CancelToken

WORKER_MODULES = (
    "pipeline.cylinder.detect",
    "pipeline.stalks.detect",
    "pipeline.grasp.detect",
    "pipeline.frontend.stitch",
    "pipeline.twin.generate",
)
"""Imported by every worker process when it starts, so a job does not wait for them."""

WORKER_NICENESS = 10
"""How much lower than the server's the worker processes' CPU priority is (``os.nice``)."""

_queue: Any = None
"""The progress queue of this worker process's pool (set by :func:`init_worker`)."""


def exit_with_parent() -> None:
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


def init_worker(queue: Any) -> None:
    global _queue
    exit_with_parent()
    # Pipeline work is bulk CPU: at a lower priority it gets the cores the server's process
    # leaves idle, so a twin render or a study never delays a request, a heartbeat or the
    # robot's control thread, which all run in the server's process. The SyncManager's process
    # keeps the server's priority: it does no work of its own, it answers the cancel flags a
    # request sets and waits on.
    with contextlib.suppress(OSError):  # not permitted (a container's policy): run as is
        os.nice(WORKER_NICENESS)
    _queue = queue
    from importlib import import_module

    from pipeline.o3d import open3d

    open3d()
    for name in WORKER_MODULES:
        import_module(name)


def warm() -> int:
    time.sleep(0.2)  # long enough for the pool to start every worker, not reuse one
    return multiprocessing.current_process().pid or 0


class Reporter:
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


def call_in_worker(
    fn: Callable[..., Any], job_id: int, args: tuple[Any, ...], flag: Any, pids: Any
) -> Any:
    """A job's call in a worker process: not started if it was cancelled while it waited; the
    worker's pid noted in the manager's ``pids`` (a synchronous call, so it is known before the
    function runs: if this worker ends, its job is the one that fails); progress sent back
    through the queue."""
    if flag.is_set():
        raise Cancelled("cancelled before it started")
    pids[job_id] = os.getpid()
    _queue.put((job_id, 0.0, "started"))
    progress = Reporter(lambda j, f, m: _queue.put((j, f, m)), job_id)
    return fn(*args, progress=progress, cancel=CancelToken(flag))


def why_ended(exitcode: int | None) -> str:
    """A job's error when its worker process ended with ``exitcode`` (negative: the signal)."""
    if exitcode is None:
        return "worker process ended unexpectedly"
    if exitcode < 0:
        try:
            name = f" ({signal.Signals(-exitcode).name})"
        except ValueError:
            name = ""
        return f"worker process ended: signal {-exitcode}{name}"
    return f"worker process ended: exit code {exitcode}"
