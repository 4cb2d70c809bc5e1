"""The arm's motion plan of Figure 4.4, with velocity and acceleration limits.

(a) hold while imaging; the stage goes to the target height; (b) the arm turns so that link 2
lies on a line through the target (an IK solve with link 2 lengthened by the approach distance);
(c) the end effector runs a straight line to the target; (d) the same line back out; (e) home.

The stage move and the alignment rotation overlap where that is safe (see
:class:`hardware.config.TrajectoryParams`): the arm starts turning as early as it can while it
stays inside the robot's own corridor until the stage is at the target height. The "stage"
segment is the stage's lead alone, "align" the rest of both moves; the two share one profile
and the robot does not stop between them. Joint moves follow trapezoidal profiles of a path
parameter (the arm's two joints synchronised, the stage on its own), sized so every axis stays
within its limits; the arm's speeds are also capped so that its drives, braking at their peak
torque, can take up its momentum within ``estop_stop_s`` (:func:`arm_momentum`). Straight
lines do the same in Cartesian space and are slowed until the joint velocities they need are
within limits too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hardware import kinematics as kin
from hardware.config import X5_MOTORS, RobotConfig
from hardware.sim.models import ArmDynamics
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


@dataclass(frozen=True)
class AxisProfiles:
    """Each axis i on its own rest-to-rest trapezoid of a path parameter from ``q_from[i]`` to
    ``q_to[i]``, starting at ``start_s[i]`` with path speed and acceleration ``limits[i]``
    (1/s, 1/s^2). Axes with equal start and limits move in sync (a joint-space line)."""

    q_from: np.ndarray
    q_to: np.ndarray
    start_s: np.ndarray
    limits: np.ndarray

    @property
    def duration_s(self) -> float:
        ends = [
            t0 + trapezoid(1.0, v, a, np.zeros(1))[2] if d != 0 else 0.0
            for t0, (v, a), d in zip(
                self.start_s, self.limits, self.q_to - self.q_from, strict=True
            )
        ]
        return float(max(ends))

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) positions and velocities at times ``t`` (n,) from the profiles' start."""
        d = self.q_to - self.q_from
        q = np.repeat(self.q_from[None, :], t.size, axis=0)
        qd = np.zeros_like(q)
        for i in np.flatnonzero(d):
            s, sd, _ = trapezoid(1.0, self.limits[i, 0], self.limits[i, 1], t - self.start_s[i])
            q[:, i] += s * d[i]
            qd[:, i] = sd * d[i]
        return q, qd


@dataclass
class Segment:
    """One named part of the plan, sampled as joint references ``q``, ``qd`` (3,) at time t.
    ``path_limits``: speed and acceleration of the path parameter s in [0, 1] (1/s, 1/s^2);
    ``line``: the Cartesian end points of a straight-line segment (else a joint move);
    ``profile``: per-axis profiles sampled from ``t0_s`` on (a part of an overlapped move);
    ``settle``: whether the robot settles on ``q1`` afterwards (False mid-motion)."""

    name: str
    duration_s: float
    q0: np.ndarray
    q1: np.ndarray
    path_limits: tuple[float, float] = (1.0, 1.0)
    line: tuple[np.ndarray, np.ndarray] | None = None
    config: RobotConfig | None = field(default=None, repr=False)
    elbow: kin.Elbow = "auto"
    profile: AxisProfiles | None = None
    t0_s: float = 0.0
    settle: bool = True

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """References at times ``t`` from the segment's start: (..., 3) positions, velocities."""
        t = np.asarray(t, dtype=np.float64)
        if self.profile is not None:
            q, qd = self.profile.sample(np.atleast_1d(np.minimum(t, self.duration_s)) + self.t0_s)
            return (q[0], qd[0]) if t.ndim == 0 else (q, qd)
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


def arm_momentum(config: RobotConfig, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Generalised momenta (..., 2) of the arm's joints, M(theta2) qd (N m s). Braking at
    constant torque tau, joint i needs |p_i| / tau_i to stop: joint 1 must also take up the
    momentum of link 2 swinging about the elbow, whatever joint 2 does."""
    dyn = ArmDynamics(config.arm)
    q, qd = np.atleast_2d(q), np.atleast_2d(qd)
    m = np.array([dyn.mass_matrix(float(t2)) for t2 in q[:, 2]])  # (n, 2, 2)
    return np.einsum("nij,nj->ni", m, qd[:, 1:])


def _momentum_ratio(config: RobotConfig, q: np.ndarray, qd: np.ndarray) -> float:
    """Largest |momentum| along samples as a fraction of what the drives' peak torques stop
    within ``estop_stop_s``."""
    peak = np.array([X5_MOTORS[m].peak_torque_nm for m in config.arm.motors])
    budget = peak * config.trajectory.estop_stop_s
    return float(np.max(np.abs(arm_momentum(config, q, qd)) / budget))


def planning_limits(config: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration limits the plan uses (stage, joint 1, joint 2)."""
    frac = config.trajectory.limit_fraction
    v_lim = np.asarray(config.velocity_limits()) * frac
    return v_lim, np.asarray(config.accel_limits()) * frac


def _stoppable_path_speed(config: RobotConfig, q0: np.ndarray, q1: np.ndarray, v_s: float) -> float:
    """Path speed ``v_s`` of a joint-space line q0 -> q1, lowered so the arm's momentum stays
    stoppable at peak torque within ``estop_stop_s`` everywhere along the line."""
    s = np.linspace(0.0, 1.0, 33)[:, None]
    q = q0 + s * (q1 - q0)
    ratio = _momentum_ratio(config, q, np.broadcast_to((q1 - q0) * v_s, q.shape))
    return v_s / ratio if ratio > 1.0 else v_s


def _path_limits(delta: np.ndarray, v_lim: np.ndarray, a_lim: np.ndarray) -> tuple[float, float]:
    """Path-parameter speed and acceleration keeping every axis within its limits."""
    with np.errstate(divide="ignore"):
        v_s = np.min(np.where(np.abs(delta) > 0, v_lim / np.abs(delta), np.inf))
        a_s = np.min(np.where(np.abs(delta) > 0, a_lim / np.abs(delta), np.inf))
    return float(v_s), float(a_s)


def joint_move(name: str, config: RobotConfig, q0: np.ndarray, q1: np.ndarray) -> Segment:
    """A synchronised straight move in joint space."""
    v_lim, a_lim = planning_limits(config)
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    if not np.any(q1 != q0):
        return hold(name, q0, 0.0)
    v_s, a_s = _path_limits(q1 - q0, v_lim, a_lim)
    v_s = _stoppable_path_speed(config, q0, q1, v_s)
    _, _, total = trapezoid(1.0, v_s, a_s, np.zeros(1))
    return Segment(name, total, q0, q1, (v_s, a_s))


def line_move(
    name: str, config: RobotConfig, p0: np.ndarray, p1: np.ndarray, elbow: kin.Elbow
) -> Segment:
    """A straight Cartesian line from ``p0`` to ``p1`` at fixed height, within joint limits."""
    tp = config.trajectory
    arm, stage = config.arm, config.stage
    q0 = kin.solve(arm, stage, p0, elbow)
    q1 = kin.solve(arm, stage, p1, elbow)
    length = float(np.linalg.norm(np.asarray(p1) - np.asarray(p0)))
    v_s, a_s = tp.line_speed_m_s / length, tp.line_accel_m_s2 / length
    seg = Segment(name, 0.0, q0, q1, (v_s, a_s), (np.asarray(p0), np.asarray(p1)), config, elbow)
    v_lim = planning_limits(config)[0]
    for _ in range(20):  # slow the line until the joints keep up
        _, _, total = trapezoid(1.0, seg.path_limits[0], seg.path_limits[1], np.zeros(1))
        q, qd = seg.sample(np.linspace(0.0, total, 64))
        ratio = max(float(np.max(np.abs(qd) / v_lim)), _momentum_ratio(config, q, qd))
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


def _arm_start(config: RobotConfig, stage: AxisProfiles, arm: AxisProfiles, z_goal: float) -> float:
    """Earliest start of the arm's rotation (s after the stage starts) keeping the arm inside
    the corridor until the stage is within the overlap tolerance of ``z_goal``. Both profiles
    start at 0; the arm's joints share one path parameter."""
    tp, dt = config.trajectory, 0.001
    s = np.linspace(0.0, 1.0, 401)
    q = arm.q_from + s[:, None] * (arm.q_to - arm.q_from)
    y = np.stack(
        [kin.elbow_position(config.arm, q)[:, 1], kin.forward(config.arm, config.stage, q)[:, 1]]
    )
    outside = np.abs(y).max(axis=0) + tp.gripper_half_width_m > tp.corridor_half_width_m
    if not outside.any():
        return 0.0
    s_exit = float(s[max(int(np.argmax(outside)) - 1, 0)])  # the last sample inside
    t = np.arange(0.0, max(arm.duration_s, stage.duration_s) + dt, dt)
    s_arm = trapezoid(1.0, arm.limits[1, 0], arm.limits[1, 1], t)[0]
    t_exit = float(t[np.argmax(s_arm >= s_exit - 1e-12)])
    z = stage.sample(t)[0][:, 0]
    near = np.abs(z - z_goal) <= tp.overlap_height_tolerance_m
    t_height = float(t[np.argmax(near)]) if near.any() else stage.duration_s
    return max(0.0, t_height - t_exit + dt)


def stage_and_align(
    config: RobotConfig, q_start: np.ndarray, q_pre: np.ndarray
) -> tuple[Segment, Segment]:
    """The stage's move to ``q_pre[0]`` and the arm's rotation to ``q_pre[1:]``, overlapped as
    far as the corridor rule allows: the "stage" lead and the "align" rest."""
    v_lim, a_lim = planning_limits(config)
    q_start, q_pre = np.asarray(q_start, dtype=np.float64), np.asarray(q_pre, dtype=np.float64)
    d = q_pre - q_start
    limits = np.ones((3, 2))
    if d[0] != 0.0:
        limits[0] = v_lim[0] / abs(d[0]), a_lim[0] / abs(d[0])
    q_stage_only = np.array([q_pre[0], *q_start[1:]])
    if np.any(d[1:] != 0.0):
        v_s, a_s = _path_limits(d[1:], v_lim[1:], a_lim[1:])
        limits[1:] = _stoppable_path_speed(config, q_stage_only, q_pre, v_s), a_s
    stage = AxisProfiles(q_start, q_stage_only, np.zeros(3), limits)
    arm = AxisProfiles(q_stage_only, q_pre, np.zeros(3), limits)
    t_arm = _arm_start(config, stage, arm, float(q_pre[0])) if np.any(d[1:] != 0.0) else 0.0
    both = AxisProfiles(q_start, q_pre, np.array([0.0, t_arm, t_arm]), limits)
    t_arm = min(t_arm, both.duration_s)
    q_mid = both.sample(np.array([t_arm]))[0][0]
    lead = Segment("stage", t_arm, q_start, q_mid, profile=both, settle=False)
    rest = Segment("align", both.duration_s - t_arm, q_mid, q_pre, profile=both, t0_s=t_arm)
    return lead, rest


def plan_approach(config: RobotConfig, q_start: np.ndarray, target: np.ndarray) -> list[Segment]:
    """(a) hold, stage to height overlapped with (b) align, (c) line in. Raises Unreachable
    with the reason."""
    arm, stage = config.arm, config.stage
    t = np.asarray(target, dtype=np.float64)
    kin.solve(arm, stage, t)  # refuses bad targets (NaN, out of reach) first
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
    lead, rest = stage_and_align(config, q_start, q_pre)
    return [
        hold("hold", q_start, config.trajectory.hold_s),
        lead,
        rest,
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
