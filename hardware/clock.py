"""Clocks for the control loop: simulated (faster than real time, for tests and batch runs)
and real (wall-clock, for the console and real hardware).

The control loop only calls ``now()`` and ``sleep_until(t)``; the simulation integrates its
physics up to ``now()`` whenever it is read or commanded, so both clocks drive it alike.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator
from typing import Protocol


class Clock(Protocol):
    """Seconds since the clock started."""

    realtime: bool

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class SimClock:
    """A clock that jumps to the time it is asked to sleep until: no waiting."""

    realtime = False

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            self._t = max(self._t, float(t_s))

    def advance(self, dt_s: float) -> None:
        self.sleep_until(self.now() + dt_s)


class RealClock:
    """Monotonic wall-clock time; sleeps coarsely, then spins the last ``spin_s`` for accuracy
    (the OS sleep alone overshoots by up to a millisecond or more)."""

    realtime = True

    def __init__(self, spin_s: float = 0.0015) -> None:
        self._t0 = time.perf_counter()
        self._spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - self.now()
        if remaining > self._spin_s:
            time.sleep(remaining - self._spin_s)
        while self.now() < t_s:
            pass


def set_realtime_priority(priority: int) -> bool:
    """Run the calling thread (and the threads it starts from now on, which inherit it) under
    SCHED_FIFO at ``priority``, if the OS allows it (Linux, root or CAP_SYS_NICE); whether it
    did."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        return False
    return True


@contextlib.contextmanager
def realtime_priority(priority: int = 10) -> Iterator[bool]:
    """Run the calling thread under SCHED_FIFO at ``priority`` inside the block, if the OS
    allows it; yields whether it did. The control loop of the real machine should run this way
    so other processes cannot delay its periods."""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        yield False
        return
    if not set_realtime_priority(priority):
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, before[0], before[1])
