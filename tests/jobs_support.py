"""Job functions for the job manager's tests: importable by name (this folder is on the tests'
``sys.path``, which spawned worker processes inherit), cheap on the CPU, and cancellable."""

from __future__ import annotations

import os
import time
from typing import Any

from pipeline.progress import CancelToken, ProgressCallback


def hold(seconds: float, *, progress: ProgressCallback, cancel: CancelToken) -> dict[str, Any]:
    """Sleep ``seconds`` in short steps, reporting progress and stopping when cancelled; the
    pid of the process it ran in."""
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < seconds:
        cancel.raise_if_cancelled()
        progress(elapsed / seconds, "holding")
        time.sleep(0.02)
    return {"pid": os.getpid(), "held_s": seconds}


def niceness(*, progress: ProgressCallback, cancel: CancelToken) -> dict[str, Any]:
    """The CPU niceness of the process it runs in."""
    return {"niceness": os.nice(0)}


def keep(session: Any, job: Any, value: Any) -> Any:
    """A job's ``store`` that makes what its function returned the job's result."""
    return value
