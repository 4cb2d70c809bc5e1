"""Figure 4.4 plan: stage first, link 2 in line with the target, straight lines, limits."""

import itertools

import numpy as np
import pytest

from hardware import kinematics as kin
from hardware.config import X5_MOTORS, RobotConfig
from hardware.trajectory import (
    arm_momentum,
    plan_approach,
    plan_return,
    trapezoid,
)
from pipeline.errors import StalkbotError

CFG = RobotConfig()
HOME = np.array([CFG.stage.home_z_m, *CFG.arm.home_rad])
TARGETS = [(0.1, 0.38, 0.6), (-0.15, 0.40, 1.1), (0.2, -0.38, 0.35), (0.45, 0.1, 1.4)]


def _sampled(seg, n=400):
    t = np.linspace(0.0, seg.duration_s, n)
    q, qd = seg.sample(t)
    return t, q, qd


@pytest.mark.parametrize("target", TARGETS)
def test_plan_stays_within_velocity_and_acceleration_limits(target) -> None:
    t = np.array(target)
    segs = plan_approach(CFG, HOME, t) + plan_return(CFG, kin.solve(CFG.arm, CFG.stage, t), t)
    assert [s.name for s in segs] == ["hold", "stage", "align", "approach", "retreat", "home"]
    v_lim = np.array(CFG.velocity_limits()) * 1.001
    a_lim = np.array(CFG.accel_limits())
    for seg in segs:
        if seg.duration_s == 0:
            continue
        ts, q, qd = _sampled(seg)
        assert (np.abs(qd) <= v_lim).all(), seg.name
        if seg.line is None:  # joint moves: finite-difference acceleration of the profile
            acc = np.abs(np.diff(qd, axis=0) / np.diff(ts)[:, None])
            assert (acc <= a_lim * 1.05).all(), seg.name
        # joint references stay within joint limits
        assert (q[:, 1] >= CFG.arm.theta1_min_rad).all() and (
            q[:, 1] <= CFG.arm.theta1_max_rad
        ).all()
        assert (q[:, 0] >= CFG.stage.min_z_m).all() and (q[:, 0] <= CFG.stage.max_z_m).all()
        # rest at both ends, except where "stage" hands over to "align" mid-motion
        if seg.t0_s == 0.0:
            assert np.allclose(qd[0], 0, atol=1e-9), seg.name
        if seg.settle:
            assert np.allclose(qd[-1], 0, atol=1e-6), seg.name
    for a, b in itertools.pairwise(segs):  # continuity between segments
        assert np.allclose(a.sample(a.duration_s)[0], b.sample(0.0)[0], atol=1e-6)
        assert a.settle or np.allclose(a.sample(a.duration_s)[1], b.sample(0.0)[1], atol=1e-6)


def _outside_corridor(q: np.ndarray) -> np.ndarray:
    tp = CFG.trajectory
    y = np.stack([kin.elbow_position(CFG.arm, q)[:, 1], kin.forward(CFG.arm, CFG.stage, q)[:, 1]])
    return np.abs(y).max(axis=0) + tp.gripper_half_width_m > tp.corridor_half_width_m


@pytest.mark.parametrize("target", TARGETS)
def test_stage_overlaps_align_only_inside_the_corridor_then_straight_line(target) -> None:
    t = np.array(target)
    _, stage, align, approach = plan_approach(CFG, HOME, t)
    _, q, _ = _sampled(stage)
    assert np.allclose(q[:, 1:], HOME[1:])  # the stage's lead: only the stage moves
    _, q, _ = _sampled(align, 2000)
    assert np.isclose(q[-1, 0], t[2] - CFG.stage.tool_offset_m)
    # the arm leaves the robot's corridor only once the stage is (nearly) at the target height
    off_height = np.abs(q[:, 0] - q[-1, 0]) > CFG.trajectory.overlap_height_tolerance_m + 1e-6
    assert not (_outside_corridor(q) & off_height).any()
    # (b) link 2 points at the target: elbow, tool and target collinear
    end = align.q1
    elbow = kin.elbow_position(CFG.arm, end)
    tool = kin.forward(CFG.arm, CFG.stage, end)[:2]
    u, w = tool - elbow, t[:2] - elbow
    assert abs(u[0] * w[1] - u[1] * w[0]) < 1e-9 and np.dot(u, w) > 0
    # (c) a straight line to the target
    _, q, _ = _sampled(approach)
    p = kin.forward(CFG.arm, CFG.stage, q)
    p0, p1 = p[0], p[-1]
    assert np.allclose(p1, t, atol=1e-9)
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    off = (p - p0) - np.outer((p - p0) @ d, d)
    assert np.abs(off).max() < 1e-9
    assert np.isclose(np.linalg.norm(p1 - p0), CFG.trajectory.approach_distance_m)


def test_the_moves_overlap_for_a_row_target_and_not_from_outside_the_corridor() -> None:
    t = np.array([-0.15, 0.40, 1.1])
    _, stage, align, _ = plan_approach(CFG, HOME, t)
    assert align.sample(0.0)[0][0] < t[2] - 0.3  # the arm starts turning low, in the corridor
    assert not stage.settle and stage.duration_s < 0.1
    # starting with the arm already out over the row: stage first, then align (Figure 4.4)
    out = np.array([CFG.stage.home_z_m, np.pi / 2, 0.0])
    _, stage, align, _ = plan_approach(CFG, out, t)
    _, q, _ = _sampled(stage)
    assert np.allclose(q[:, 1:], out[1:]) and abs(q[-1, 0] - t[2]) <= 0.021
    _, q, _ = _sampled(align)
    assert np.abs(q[:, 0] - t[2]).max() <= 0.021


@pytest.mark.parametrize("target", TARGETS)
def test_planned_momentum_is_stoppable_at_peak_torque(target) -> None:
    t = np.array(target)
    segs = plan_approach(CFG, HOME, t) + plan_return(CFG, kin.solve(CFG.arm, CFG.stage, t), t)
    peak = np.array([X5_MOTORS[m].peak_torque_nm for m in CFG.arm.motors])
    for seg in segs:
        _, q, qd = _sampled(seg)
        stop_s = np.abs(arm_momentum(CFG, q, qd)) / peak
        assert stop_s.max() <= CFG.trajectory.estop_stop_s * 1.001, seg.name


def test_plan_refuses_unreachable_targets_before_anything() -> None:
    with pytest.raises(kin.Unreachable, match="NaN"):
        plan_approach(CFG, HOME, np.array([np.nan, 0.3, 0.6]))
    with pytest.raises(kin.Unreachable, match="reach"):
        plan_approach(CFG, HOME, np.array([1.0, 0.3, 0.6]))


def test_trapezoid_profile() -> None:
    t = np.linspace(0, 5, 5001)
    s, v, total = trapezoid(2.0, 1.0, 2.0, t)
    assert np.isclose(total, 2.5) and np.isclose(s[-1], 2.0) and v.max() <= 1.0 + 1e-12
    s, v, total = trapezoid(0.1, 1.0, 2.0, t)  # triangular: never reaches v_max
    assert np.isclose(s[-1], 0.1) and v.max() < 1.0 and np.isclose(total, 2 * np.sqrt(0.05))


def test_target_whose_approach_line_is_unreachable_is_explained() -> None:
    r = CFG.arm.min_reach_m + 0.002  # reachable, but the line in would start inside min reach
    with pytest.raises(StalkbotError, match="straight-line approach"):
        plan_approach(CFG, HOME, np.array([-r, 0.0, 0.6]))
