"""Progress reporting and cancellation for long operations.

Every long operation in the library takes ``progress`` and ``cancel`` keyword arguments so the
server can show a progress bar and stop a run without threads being killed. Both are optional.
"""

import threading
from collections.abc import Callable
from typing import Protocol

from pipeline.errors import Cancelled

ProgressCallback = Callable[[float, str], None]
"""Called with (fraction done in [0, 1], short description of the current step)."""


class Flag(Protocol):
    """What a cancel token needs of its flag: ``threading.Event`` and a multiprocessing
    manager's ``Event`` (which reaches a worker process) both qualify."""

    def set(self) -> None: ...

    def is_set(self) -> bool: ...


class CancelToken:
    """A thread-safe flag a caller sets to ask a running operation to stop at its next check.

    ``event`` lets the flag live elsewhere, e.g. in the server's process that started a job in
    a worker process; by default it is a fresh ``threading.Event``."""

    def __init__(self, event: Flag | None = None) -> None:
        self._event: Flag = event if event is not None else threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def raise_if_cancelled(self) -> None:
        if self._event.is_set():
            raise Cancelled("operation cancelled")


def report(progress: ProgressCallback | None, fraction: float, message: str) -> None:
    """Call ``progress`` if one was given, with the fraction clamped to [0, 1]."""
    if progress is not None:
        progress(min(1.0, max(0.0, fraction)), message)


def check(cancel: CancelToken | None) -> None:
    """Raise :class:`Cancelled` if ``cancel`` was set."""
    if cancel is not None:
        cancel.raise_if_cancelled()
