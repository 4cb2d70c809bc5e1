"""Supervisor state machine on the simulated robot: e-stop latch, watchdog, limits, events."""

import numpy as np
import pytest

from hardware.config import RobotConfig
from hardware.penetrometer import run_routine
from hardware.sim.run import make_sim_robot
from hardware.sim.stalks import upright_stalk
from hardware.supervisor import State
from hardware.trajectory import plan_approach
from pipeline.errors import StalkbotError

TARGET = np.array([0.1, 0.38, 0.6])


def _robot(**kw):
    robot, sim = make_sim_robot(RobotConfig(), [upright_stalk(TARGET)], **kw)
    return robot, sim


def test_states_and_timestamped_events() -> None:
    robot, _ = _robot()
    sup = robot.supervisor
    assert sup.state is State.INACTIVE  # configured by the robot
    robot.read_state()
    robot.activate()
    assert sup.state is State.ACTIVE
    robot.hold(0.1)
    robot.stop()
    assert sup.state is State.INACTIVE
    names = [e.name for e in sup.events]
    assert names == ["configure", "activate", "deactivate"]
    times = [e.t_s for e in sup.events]
    assert times == sorted(times) and times[-1] == pytest.approx(0.1, abs=0.01)
    with pytest.raises(StalkbotError, match="cannot configure"):
        sup.configure(RobotConfig())


def test_estop_latches_and_blocks_motion_until_reset() -> None:
    robot, sim = _robot()
    segs = plan_approach(robot.config, robot.read_state(), TARGET)
    robot.activate()
    robot.follow(segs[0])
    robot.estop("operator")
    assert robot.supervisor.state is State.ESTOPPED
    assert not sim.commands[-1][1].any()  # zero velocity commanded at once
    # further motion is refused and only zero is commanded
    q_before = robot.read_state()
    assert not robot.follow(segs[2])
    robot.wind_down(0.2)
    assert np.allclose(robot.read_state(), q_before, atol=1e-3)
    assert all(not v.any() for _, v in list(sim.commands)[-10:])
    with pytest.raises(StalkbotError, match="reset"):
        robot.activate()
    robot.supervisor.fault("joint_limit")  # a fault does not replace the e-stop
    assert robot.supervisor.state is State.ESTOPPED
    robot.supervisor.reset()
    assert robot.supervisor.state is State.INACTIVE
    robot.activate()
    assert robot.follow(segs[2])
    assert [e.name for e in robot.supervisor.events][-3:] == ["estop", "reset", "activate"]


def test_watchdog_stops_motion_without_operator_heartbeat() -> None:
    robot, sim = _robot()
    robot.auto_heartbeat = False
    segs = plan_approach(robot.config, robot.read_state(), TARGET)
    robot.activate()
    t0 = robot.clock.now()
    for _ in range(50):  # the operator is alive for 0.2 s
        robot.heartbeat()
        t_last = robot.clock.now()
        robot.tick()
    assert robot.supervisor.motion_allowed
    assert not robot.follow(segs[2])  # then goes silent during the align move
    sup = robot.supervisor
    assert sup.state is State.FAULT and sup.fault_name == "heartbeat_timeout"
    silent_for = sup.events[-1].t_s - t_last
    timeout = robot.config.supervisor.heartbeat_timeout_s
    assert timeout < silent_for <= timeout + 2 * robot.period_s
    assert t_last - t0 == pytest.approx(0.2, abs=0.01)
    robot.wind_down(0.3)
    assert not sim.commands[-1][1].any()
    assert np.abs(sim.qd[1:]).max() < 0.02


def test_routine_refuses_unreachable_target_without_moving() -> None:
    robot, sim = _robot()
    q0 = sim.q.copy()
    with pytest.raises(StalkbotError, match="unreachable"):
        run_routine(robot, np.array([0.1, 0.38, 5.0]))
    assert not sim.commands and robot.supervisor.state is State.INACTIVE
    assert np.array_equal(sim.q, q0) and not sim.qd.any()


def test_limit_checks_fault() -> None:
    robot, _ = _robot()
    robot.read_state()
    robot.activate()
    sup = robot.supervisor
    q = np.array([0.6, 3.0, 0.0])
    sup.check(0.0, q, np.array([0.0, 9.0, 0.0]), np.zeros(3), np.zeros(3), 0.0)
    assert sup.fault_name == "velocity_limit"
    sup.reset()
    robot.activate()
    sup.check(0.0, np.array([0.6, 3.0, 3.1]), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    assert sup.fault_name == "joint_limit"
    sup.reset()
    robot.activate()
    sup.check(0.0, q, np.zeros(3), np.array([0.0, 0.0, 9.0]), np.zeros(3), 0.0)
    assert sup.fault_name == "effort_limit"
    sup.reset()
    robot.activate()
    sup.check_force(215.0)
    assert sup.fault_name == "needle_overforce"
