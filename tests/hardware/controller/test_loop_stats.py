"""The control loop's health: percentiles from the histogram of its periods, missed deadlines
past the tolerance, skipped periods, and the counts since a mark."""

from __future__ import annotations

import pytest

from hardware.controller.loop_stats import BIN_S, LoopStats


class Wakes:
    """A loop's wakes, one period after the other from t = 0."""

    def __init__(self, stats: LoopStats) -> None:
        self.stats, self.t = stats, 0.0
        stats.tick(0.0, 0.0)

    def run(self, periods_s: list[float], late_s: float = 0.0) -> None:
        for p in periods_s:
            self.t += p
            self.stats.tick(self.t, late_s)


def test_percentiles_and_maximum_of_the_periods() -> None:
    stats = LoopStats(tolerance_s=0.001)
    Wakes(stats).run([0.004] * 990 + [0.0061] * 9 + [0.0123])
    s = stats.summary()
    assert s.ticks == 1000
    assert s.period_p50_ms == pytest.approx(4.0, abs=1000 * BIN_S)
    assert s.period_p99_ms == pytest.approx(4.0, abs=1000 * BIN_S)  # 990 of 1000 are 4 ms
    assert s.period_max_ms == pytest.approx(12.3)
    assert s.missed == 0


def test_missed_deadlines_are_wakes_past_the_tolerance() -> None:
    stats = LoopStats(tolerance_s=0.001)
    wakes = Wakes(stats)
    wakes.run([0.004] * 10, late_s=0.0005)
    assert stats.summary().missed == 0
    wakes.run([0.004] * 3, late_s=0.0015)
    assert stats.summary().missed == 3
    stats.skip(2)
    assert stats.summary().skipped == 2


def test_counts_since_a_mark() -> None:
    stats = LoopStats(tolerance_s=0.001)
    wakes = Wakes(stats)
    wakes.run([0.004] * 100)
    mark = stats.mark()
    wakes.run([0.008] * 10, late_s=0.004)
    since = stats.since(mark)
    assert since.ticks == 10 and since.missed == 10
    assert since.period_p50_ms == pytest.approx(8.0, abs=1000 * BIN_S)
    hist = stats.histograms()
    assert sum(hist["periods"].values()) == 110 and hist["missed"] == 10  # type: ignore[attr-defined]
