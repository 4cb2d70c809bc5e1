"""HEBI backend against hebi-py's imitation group (same API, no modules)."""

import sys

import numpy as np
import pytest

from hardware.clock import RealClock
from hardware.config import RobotConfig, SupervisorParams
from hardware.hebi_backend import HebiJointGroup, HebiParams, require_hebi
from hardware.robot import Robot
from hardware.sim.backend import SimRobot
from hardware.trajectory import joint_move
from pipeline.errors import StalkbotError

CFG = RobotConfig()


def _imitation(n: int = 2):
    import hebi  # in the test extras, so no skip without it; imported late (it is slow)

    return hebi.util.create_imitation_group(n)


def test_group_settings_and_commands_move_the_imitation_group() -> None:
    group = _imitation()
    clock = RealClock()
    joints = HebiJointGroup(group, CFG, clock, HebiParams(command_lifetime_s=0.25))
    try:
        assert group.command_lifetime == 250
        assert group.feedback_frequency == pytest.approx(500.0)
        target = np.array([3.0, -1.2])
        for _ in range(10):
            joints.command(np.array([0.5, -0.5]), target)
            clock.sleep_until(clock.now() + 0.004)
        clock.sleep_until(clock.now() + 0.02)
        fb = joints.feedback(0.1)
        assert fb is not None
        assert np.allclose(fb.position_rad, target, atol=1e-5)
        assert np.allclose(fb.velocity_rad_s, [0.5, -0.5], atol=1e-6)
        joints.stop()
        clock.sleep_until(clock.now() + 0.02)
        fb = joints.feedback(0.1)
        assert np.allclose(fb.velocity_rad_s, 0.0) and np.allclose(fb.position_rad, target)
    finally:
        joints.close()


def test_robot_drives_the_imitation_group_through_the_control_loop() -> None:
    group = _imitation()
    clock = RealClock()
    # A loaded CI machine can stall a thread for tens of ms: timing is not under test here.
    cfg = CFG.model_copy(update={"supervisor": SupervisorParams(feedback_timeout_s=0.5)})
    backend = SimRobot(cfg, clock)  # stage, plunger and load cell simulated
    joints = HebiJointGroup(group, cfg, clock)
    backend.joints = joints
    start = np.array([CFG.stage.home_z_m, 3.0, 0.0])
    try:
        joints.command(np.zeros(2), start[1:])
        clock.sleep_until(clock.now() + 0.05)
        robot = Robot(backend, cfg, clock)
        q0 = robot.read_state()
        assert np.allclose(q0, start, atol=1e-6)
        robot.activate()
        goal = start + np.array([0.0, 0.2, -0.3])
        ok = robot.follow(joint_move("move", cfg, q0, goal))
        assert ok, robot.supervisor.events
        q = robot.read_state()
        assert np.allclose(q[1:], goal[1:], atol=0.02)
        robot.estop("test")
        assert robot.supervisor.state.value == "estopped"
    finally:
        joints.close()


def test_wrong_group_size_is_refused() -> None:
    with pytest.raises(StalkbotError, match="2 HEBI modules"):
        HebiJointGroup(_imitation(3), CFG, RealClock())


def test_missing_extra_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "hebi", None)  # import hebi now raises ImportError
    with pytest.raises(StalkbotError, match=r"optional extra 'hebi'.*stalkbot\[hebi\]"):
        require_hebi()
