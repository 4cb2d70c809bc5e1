"""The control loop's health: the distribution of its periods and the deadlines it missed.

Each period the loop reports when it woke; :class:`LoopStats` keeps a histogram of the time
between wakes (0.05 ms bins up to 100 ms, and one bin past that), how late each wake was after
its deadline, how many wakes were later than the tolerance (a missed deadline) and how many
whole periods were skipped. A histogram costs one increment a period and gives percentiles at
any time, over the controller's life or since a mark (a routine's start).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BIN_S = 5e-5
BINS = 2000
"""0.05 ms bins up to 100 ms; longer periods fall in the last bin (their maximum is kept)."""


@dataclass
class LoopSummary:
    """Periods (ms) at the 50th and 99th percentiles and their maximum, over ``ticks``
    periods; ``missed`` wakes later than the tolerance; ``skipped`` periods not run at all."""

    ticks: int
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    late_p99_ms: float
    missed: int
    skipped: int

    def to_dict(self) -> dict[str, float | int]:
        return {
            "ticks": self.ticks,
            "period_p50_ms": round(self.period_p50_ms, 3),
            "period_p99_ms": round(self.period_p99_ms, 3),
            "period_max_ms": round(self.period_max_ms, 3),
            "late_p99_ms": round(self.late_p99_ms, 3),
            "missed": self.missed,
            "skipped": self.skipped,
        }


class LoopStats:
    """Counts of one loop (module docstring); ``tolerance_s`` is how late a wake may be."""

    def __init__(self, tolerance_s: float) -> None:
        self.tolerance_s = tolerance_s
        self.periods = np.zeros(BINS, dtype=np.int64)
        self.lateness = np.zeros(BINS, dtype=np.int64)
        self.max_period_s = 0.0
        self.missed = 0
        self.skipped = 0
        self._last_wake: float | None = None

    def tick(self, t_wake_s: float, late_s: float) -> None:
        """A wake at ``t_wake_s`` that came ``late_s`` after its deadline."""
        if self._last_wake is not None:
            period = max(0.0, t_wake_s - self._last_wake)
            self.periods[min(int(period / BIN_S), BINS - 1)] += 1
            if period > self.max_period_s:
                self.max_period_s = period
        self._last_wake = t_wake_s
        self.lateness[min(max(int(late_s / BIN_S), 0), BINS - 1)] += 1
        if late_s > self.tolerance_s:
            self.missed += 1

    def skip(self, periods: int) -> None:
        self.skipped += periods

    def pause(self) -> None:
        """The loop stops on purpose (the process closes): the next wake starts afresh."""
        self._last_wake = None

    def histograms(self) -> dict[str, object]:
        """The counts as JSON: the bins' width (ms), the non-empty bins of the periods and of
        the lateness (``{bin index: count}``), the missed deadlines and skipped periods."""
        return {
            "bin_ms": 1000 * BIN_S,
            "periods": {str(i): int(self.periods[i]) for i in np.flatnonzero(self.periods)},
            "lateness": {str(i): int(self.lateness[i]) for i in np.flatnonzero(self.lateness)},
            "missed": self.missed,
            "skipped": self.skipped,
            "max_period_ms": 1000 * self.max_period_s,
        }

    def mark(self) -> LoopMark:
        """The counts now, to summarise what happens after (:meth:`since`)."""
        return LoopMark(self.periods.copy(), self.lateness.copy(), self.missed, self.skipped)

    def summary(self) -> LoopSummary:
        """Over the loop's whole life."""
        return _summarise(self.periods, self.lateness, self.missed, self.skipped, self.max_period_s)

    def since(self, mark: LoopMark) -> LoopSummary:
        """Since ``mark`` (the maximum is the histogram bin's upper edge)."""
        periods = self.periods - mark.periods
        return _summarise(
            periods,
            self.lateness - mark.lateness,
            self.missed - mark.missed,
            self.skipped - mark.skipped,
            None,
        )


@dataclass
class LoopMark:
    periods: np.ndarray
    lateness: np.ndarray
    missed: int
    skipped: int


def _percentile_s(hist: np.ndarray, q: float) -> float:
    total = int(hist.sum())
    if total == 0:
        return 0.0
    k = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
    return (k + 0.5) * BIN_S  # the bin's middle: within 0.025 ms of the period measured


def _summarise(
    periods: np.ndarray, lateness: np.ndarray, missed: int, skipped: int, max_s: float | None
) -> LoopSummary:
    n = int(periods.sum())
    if max_s is None:
        nz = np.flatnonzero(periods)
        max_s = 0.0 if nz.size == 0 else float(nz[-1] + 1) * BIN_S
    return LoopSummary(
        ticks=n,
        period_p50_ms=1000 * _percentile_s(periods, 0.5),
        period_p99_ms=1000 * _percentile_s(periods, 0.99),
        period_max_ms=1000 * max_s,
        late_p99_ms=1000 * _percentile_s(lateness, 0.99),
        missed=missed,
        skipped=skipped,
    )
