"""Clocks: the simulated one jumps, the real one never wakes early; real-time priority."""

import os

from hardware.clock import RealClock, SimClock, realtime_priority


def test_sim_clock_jumps_and_never_goes_back() -> None:
    c = SimClock()
    c.sleep_until(2.5)
    assert c.now() == 2.5
    c.sleep_until(1.0)
    assert c.now() == 2.5
    c.advance(0.5)
    assert c.now() == 3.0 and not c.realtime


def test_real_clock_never_wakes_early() -> None:
    c = RealClock()
    for k in range(1, 6):
        t = c.now() + 0.002 * k
        c.sleep_until(t)
        assert c.now() >= t
    assert c.realtime


def test_realtime_priority_is_restored() -> None:
    before = os.sched_getscheduler(0)
    with realtime_priority(5) as ok:
        if ok:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
    assert os.sched_getscheduler(0) == before
