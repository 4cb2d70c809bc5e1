"""The arm's motion plan of Figure 4.4, with velocity and acceleration limits.

(a) hold while imaging; the stage goes to the target height first; (b) the arm turns so that
link 2 lies on a line through the target (an IK solve with link 2 lengthened by the approach
distance); (c) the end effector runs a straight line to the target; (d) the same line back out;
(e) home. Joint moves follow a synchronised trapezoidal profile of the path parameter, sized so
every axis stays within its own limits; straight lines do the same in Cartesian space and are
slowed until the joint velocities they need are within limits too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hardware import kinematics as kin
from hardware.config import RobotConfig
from pipeline.errors import StalkbotError


def trapezoid(
    distance: float, v_max: float, a_max: float, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Position and velocity along a rest-to-rest move of ``distance`` >= 0 at times ``t``."""
    if distance <= 0.0:
        z = np.zeros_like(t, dtype=np.float64)
        return z, z.copy(), 0.0
    t_acc = v_max / a_max
    if a_max * t_acc * t_acc >= distance:  # triangular profile
        t_acc = float(np.sqrt(distance / a_max))
        v_peak = a_max * t_acc
        t_flat = 0.0
    else:
        v_peak = v_max
        t_flat = (distance - a_max * t_acc * t_acc) / v_max
    total = 2.0 * t_acc + t_flat
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, total)
    t_dec = t - t_acc - t_flat
    s = np.where(
        t < t_acc,
        0.5 * a_max * t * t,
        np.where(
            t < t_acc + t_flat,
            0.5 * a_max * t_acc * t_acc + v_peak * (t - t_acc),
            distance - 0.5 * a_max * np.square(t_acc - t_dec),
        ),
    )
    v = np.where(
        t < t_acc, a_max * t, np.where(t < t_acc + t_flat, v_peak, a_max * (t_acc - t_dec))
    )
    return s, np.maximum(v, 0.0), total


@dataclass
class Segment:
    """One named part of the plan, sampled as joint references ``q``, ``qd`` (3,) at time t.
    ``path_limits``: speed and acceleration of the path parameter s in [0, 1] (1/s, 1/s^2);
    ``line``: the Cartesian end points of a straight-line segment (else a joint move)."""

    name: str
    duration_s: float
    q0: np.ndarray
    q1: np.ndarray
    path_limits: tuple[float, float] = (1.0, 1.0)
    line: tuple[np.ndarray, np.ndarray] | None = None
    config: RobotConfig | None = field(default=None, repr=False)
    elbow: kin.Elbow = "auto"

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """References at times ``t`` from the segment's start: (..., 3) positions, velocities."""
        t = np.asarray(t, dtype=np.float64)
        v_s, a_s = self.path_limits
        s, sd, _ = trapezoid(1.0, v_s, a_s, np.atleast_1d(t))
        if self.line is None:
            d = self.q1 - self.q0
            q = self.q0 + s[:, None] * d
            qd = sd[:, None] * d
        else:
            assert self.config is not None
            p0, p1 = self.line
            p = p0 + s[:, None] * (p1 - p0)
            arm, stage = self.config.arm, self.config.stage
            q = kin.inverse(arm, stage, p, self.elbow).q
            pd = sd[:, None] * (p1 - p0)
            jac = kin.jacobian_planar(arm, q)
            qd = np.zeros_like(q)
            qd[:, 1:] = np.linalg.solve(jac, pd[:, :2, None])[..., 0]
        if t.ndim == 0:
            return q[0], qd[0]
        return q, qd


def _path_limits(delta: np.ndarray, v_lim: np.ndarray, a_lim: np.ndarray) -> tuple[float, float]:
    """Path-parameter speed and acceleration keeping every axis within its limits."""
    with np.errstate(divide="ignore"):
        v_s = np.min(np.where(np.abs(delta) > 0, v_lim / np.abs(delta), np.inf))
        a_s = np.min(np.where(np.abs(delta) > 0, a_lim / np.abs(delta), np.inf))
    return float(v_s), float(a_s)


def joint_move(name: str, config: RobotConfig, q0: np.ndarray, q1: np.ndarray) -> Segment:
    """A synchronised straight move in joint space."""
    frac = config.trajectory.limit_fraction
    v_lim = np.asarray(config.velocity_limits()) * frac
    a_lim = np.asarray(config.accel_limits()) * frac
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    if not np.any(q1 != q0):
        return hold(name, q0, 0.0)
    v_s, a_s = _path_limits(q1 - q0, v_lim, a_lim)
    _, _, total = trapezoid(1.0, v_s, a_s, np.zeros(1))
    return Segment(name, total, q0, q1, (v_s, a_s))


def line_move(
    name: str, config: RobotConfig, p0: np.ndarray, p1: np.ndarray, elbow: kin.Elbow
) -> Segment:
    """A straight Cartesian line from ``p0`` to ``p1`` at fixed height, within joint limits."""
    tp = config.trajectory
    frac = tp.limit_fraction
    arm, stage = config.arm, config.stage
    q0 = kin.solve(arm, stage, p0, elbow)
    q1 = kin.solve(arm, stage, p1, elbow)
    length = float(np.linalg.norm(np.asarray(p1) - np.asarray(p0)))
    v_s, a_s = tp.line_speed_m_s / length, tp.line_accel_m_s2 / length
    seg = Segment(name, 0.0, q0, q1, (v_s, a_s), (np.asarray(p0), np.asarray(p1)), config, elbow)
    v_lim = np.asarray(config.velocity_limits()) * frac
    for _ in range(20):  # slow the line until the joints keep up
        _, _, total = trapezoid(1.0, seg.path_limits[0], seg.path_limits[1], np.zeros(1))
        _, qd = seg.sample(np.linspace(0.0, total, 64))
        ratio = float(np.max(np.abs(qd) / v_lim))
        seg.duration_s = total
        if ratio <= 1.0:
            break
        seg.path_limits = (seg.path_limits[0] / ratio, seg.path_limits[1] / ratio**2)
    return seg


def hold(name: str, q: np.ndarray, duration_s: float) -> Segment:
    q = np.asarray(q, dtype=np.float64)
    return Segment(name, duration_s, q, q.copy(), (1.0, 1.0))


def pre_approach(config: RobotConfig, target: np.ndarray, elbow: kin.Elbow) -> np.ndarray:
    """Start of line (c): link 2 on a line through the target, ``approach_distance_m`` short."""
    arm = config.arm
    d = config.trajectory.approach_distance_m
    t = np.asarray(target, dtype=np.float64)
    sign = kin.elbow_sign(np.array([t[1]]), elbow)
    t1, _, _ = kin.planar_ik(t[:1], t[1:2], arm.link1_length_m, arm.link2_length_m + d, sign)
    e = arm.link1_length_m * np.array([np.cos(t1[0]), np.sin(t1[0])])
    u = (t[:2] - e) / np.linalg.norm(t[:2] - e)
    return np.array([*(e + arm.link2_length_m * u), t[2]])


def plan_approach(config: RobotConfig, q_start: np.ndarray, target: np.ndarray) -> list[Segment]:
    """(a) hold, stage to height, (b) align, (c) line in. Raises Unreachable with the reason."""
    arm, stage = config.arm, config.stage
    t = np.asarray(target, dtype=np.float64)
    q_target = kin.solve(arm, stage, t)  # refuses bad targets (NaN, out of reach) first
    elbow: kin.Elbow = "left" if t[1] >= 0 else "right"
    p_pre = pre_approach(config, t, elbow)
    try:
        q_pre = kin.solve(arm, stage, p_pre, elbow)
    except kin.Unreachable as exc:
        raise StalkbotError(
            f"target ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m is reachable but its straight-line "
            f"approach is not: the start of the line {exc.reason}; try a target further out"
        ) from exc
    q_start = np.asarray(q_start, dtype=np.float64)
    q_stage = np.array([q_target[0], q_start[1], q_start[2]])
    return [
        hold("hold", q_start, config.trajectory.hold_s),
        joint_move("stage", config, q_start, q_stage),
        joint_move("align", config, q_stage, q_pre),
        line_move("approach", config, p_pre, t, elbow),
    ]


def plan_return(config: RobotConfig, q_at_target: np.ndarray, target: np.ndarray) -> list[Segment]:
    """(d) line out and (e) home (arm and stage)."""
    t = np.asarray(target, dtype=np.float64)
    elbow: kin.Elbow = "left" if t[1] >= 0 else "right"
    p_pre = pre_approach(config, t, elbow)
    out = line_move("retreat", config, t, p_pre, elbow)
    home = np.array([config.stage.home_z_m, *config.arm.home_rad])
    return [out, joint_move("home", config, out.q1, home)]
