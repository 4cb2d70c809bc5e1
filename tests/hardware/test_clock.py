"""Clocks: the simulated one jumps, the real one never wakes early; real-time priority."""

import os
import subprocess
import sys

from hardware.clock import RealClock, SimClock, realtime_priority

ASK_FIFO = """
import os
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
except OSError:
    raise SystemExit(1)
"""


def _policy() -> tuple[int, int]:
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def _fifo_allowed() -> bool:
    """Whether the OS lets this user run under SCHED_FIFO, asked by a child process of its own
    (this process's scheduling is left alone)."""
    return subprocess.run([sys.executable, "-c", ASK_FIFO], timeout=60).returncode == 0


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


def test_realtime_priority_is_taken_where_allowed_and_restored() -> None:
    allowed = _fifo_allowed()
    before = _policy()
    with realtime_priority(5) as ok:
        inside = _policy()
    assert ok is allowed
    assert inside == ((os.SCHED_FIFO, 5) if allowed else before)
    assert _policy() == before


def test_a_refused_realtime_priority_changes_nothing() -> None:
    before = _policy()
    with realtime_priority(os.sched_get_priority_max(os.SCHED_FIFO) + 1) as ok:  # EINVAL
        inside = _policy()
    assert ok is False and inside == before
    assert _policy() == before


def test_control_loop_keeps_its_deadline_grid_after_an_overrun() -> None:
    import numpy as np

    from hardware.config import RobotConfig
    from hardware.sim.run import make_sim_robot

    robot, _ = make_sim_robot(RobotConfig(), log=True)
    robot.activate()
    for k in range(20):
        if k == 10:
            robot.clock.advance(0.0123)  # a stall of about three periods: two deadlines missed
        robot.tick()
    t = np.asarray(robot.log.t_s)
    phase = (t - t[0]) / robot.period_s
    after = phase[12:]  # after the late period: back on the grid, no drift, no catch-up burst
    assert np.allclose(after, np.round(after), atol=1e-9)
    assert robot.loop.skipped == 2 and np.all(np.diff(t[12:]) > 0.9 * robot.period_s)
