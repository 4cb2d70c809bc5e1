"""The simulation backend: a robot that behaves like the machine of chapter 4.

Physics runs in fixed substeps (2 kHz by default) and is integrated lazily up to the clock's
``now()`` whenever a backend interface is read or commanded, so a :class:`SimClock` runs it as
fast as the CPU allows and a :class:`RealClock` in real time. Joints: each X5 module's onboard
velocity loop, limited by the torque-speed line of Appendix A, drives the arm's inertia (point
masses and rods, Coriolis included); told to stop (``joints.stop()``, the e-stop path) the
drives brake at their peak torque until a new motion command arrives. Stage: velocity servo
limited to 1.6 m/s and 8 m/s^2.
Plunger: ball screw with a force-speed line (0.1 m/s free, 250 N stall); the fingers close on
the stalk the tool holds, the v-block circuit closes at its diameter, then the needle meets the
rind (:func:`hardware.sim.models.rind_force`).

Injected faults (``fault=``, from ``SimParams.fault_at_s``): ``encoder_dropout`` (joint 2 reads
NaN), ``comm_timeout`` (feedback freezes and commands are lost for ``outage_s``; the modules'
command lifetime stops them), ``motor_stall`` (joint 2 jams), ``loadcell_saturation`` (the
amplifier reads full scale once the needle bears load) and ``vblock_stuck`` (the v-block cannot
slide, from the start, so the fingers jam on the stalk with the circuit open).
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware import kinematics as kin
from hardware.clock import Clock
from hardware.config import X5_MOTORS, RobotConfig
from hardware.faults import check_fault_name
from hardware.interfaces import AxisFeedback, ForceSamples, JointFeedback
from hardware.sim.models import ArmDynamics, clip_torque, rind_force
from hardware.sim.stalks import LeafGeometry, StalkGeometry

COMMAND_HISTORY = 5000
"""Joint commands kept for inspection (20 s at 250 Hz)."""


class SimParams(BaseModel):
    """Simulation constants (assumptions where the thesis gives none)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    physics_rate_hz: float = Field(default=2000.0, gt=0.0)
    velocity_loop_gain_nm_s: tuple[float, float] = (40.0, 20.0)
    brake_gain_nm_s: tuple[float, float] = Field(
        default=(40.0, 20.0), description="module velocity loop while stopping (e-stop)"
    )
    joint_friction_nm_s: float = Field(default=0.02, ge=0.0)
    stage_time_constant_s: float = Field(default=0.01, gt=0.0)
    plunger_time_constant_s: float = Field(default=0.005, gt=0.0)
    command_lifetime_s: float = Field(default=0.1, gt=0.0, description="module-side watchdog")
    encoder_noise_rad: float = Field(default=2e-5, ge=0.0)
    rind_break_depth_m: float = Field(default=0.0012, gt=0.0)
    rind_strength_cv: float = Field(default=0.06, ge=0.0, description="scatter per puncture")
    pith_fraction: float = Field(default=0.25, gt=0.0, lt=1.0)
    diameter_noise_sd_m: float = Field(default=0.0003, ge=0.0, description="stalk out-of-round")
    fault_at_s: float = Field(default=0.8, ge=0.0, description="when an injected fault starts")
    outage_s: float = Field(default=0.2, gt=0.0, description="comm_timeout's link outage")


class SimRobot:
    """The simulated machine; exposes the :mod:`hardware.interfaces` protocols as attributes."""

    def __init__(
        self,
        config: RobotConfig,
        clock: Clock,
        stalks: list[StalkGeometry] | None = None,
        *,
        leaves: list[LeafGeometry] | None = None,
        seed: int | np.random.Generator | None = 0,
        params: SimParams | None = None,
        fault: str | None = None,
        q0: np.ndarray | None = None,
    ) -> None:
        self.config = config
        self.params = params or SimParams()
        self.clock = clock
        self.stalks = list(stalks or [])
        self.rng = np.random.default_rng(seed)
        self.fault = check_fault_name(fault) if fault is not None else None
        self._dyn = ArmDynamics(config.arm)
        motors = [X5_MOTORS[m] for m in config.arm.motors]
        self._tau_m = [m.continuous_torque_nm for m in motors]
        self._tau_peak = [m.peak_torque_nm for m in motors]
        self._w_m = [m.no_load_speed_rad_s for m in motors]
        self._dt = 1.0 / self.params.physics_rate_hz
        self.t = clock.now()
        home = np.array([config.stage.home_z_m, *config.arm.home_rad])
        self.q = np.array(home if q0 is None else q0, dtype=np.float64)
        self.qd = np.zeros(3)
        self.effort = np.zeros(3)
        self.v_target = np.zeros(3)
        self.cmd_t = self.t
        self.braking = False  # zero velocity at the drives' peak torque (e-stop, stop())
        self.commands: deque[tuple[float, np.ndarray]] = deque(maxlen=COMMAND_HISTORY)
        self.p = 0.0  # plunger position, m (0 = open)
        self.pd = 0.0
        self.p_target = 0.0
        self.p_cmd_t = self.t
        self.needle_force = 0.0
        self.leaves = list(leaves or [])
        self.stalk: int | None = None  # the stalk between the fingers
        self.leaf: int | None = None  # or the leaf
        self.last_gripped: int | None = None
        self.contact_p = math.nan
        self.strength = math.nan
        self.broken = False
        self._samples_t: list[float] = []
        self._samples_f: list[float] = []
        self._offset_n = 0.0
        self._frozen: tuple[JointFeedback, AxisFeedback] | None = None
        self._noise_buf: list[float] = []
        self._lock = threading.RLock()
        self.joints = _Joints(self)
        self.stage = _Stage(self)
        self.plunger = _Plunger(self)
        self.vblock = _VBlock(self)
        self.loadcell = _LoadCell(self)

    # -- faults --------------------------------------------------------------------------
    def fault_active(self, name: str) -> bool:
        if self.fault != name or self.t < self.params.fault_at_s:
            return False
        # A lost link comes back after an outage; the other faults persist.
        return name != "comm_timeout" or self.t < self.params.fault_at_s + self.params.outage_s

    def set_scene(self, stalks: list[StalkGeometry], leaves: list[LeafGeometry]) -> None:
        """Replace the stalks and leaves the arm can touch (robot frame), between two steps of
        the physics (thread-safe)."""
        with self._lock:
            self.stalks, self.leaves = stalks, leaves

    def command_log(self) -> list[tuple[float, np.ndarray]]:
        """A snapshot of the joint commands kept (time s, velocity rad/s), oldest first; safe
        while a control thread is still sending."""
        with self._lock:
            return list(self.commands)

    # -- physics -------------------------------------------------------------------------
    def sync(self) -> None:
        """Integrate up to the clock's current time (thread-safe)."""
        with self._lock:
            t_now = self.clock.now()
            while self.t + self._dt <= t_now + 1e-12:
                self._step(self._dt)

    def _step(self, dt: float) -> None:
        p = self.params
        self.t += dt
        if self.fault_active("comm_timeout"):
            if self._frozen is None:
                self._frozen = (self.joints.read(), self.stage.read())
        else:
            self._frozen = None
        live = self.t - self.cmd_t <= p.command_lifetime_s
        v0, v1, v2 = (float(v) for v in self.v_target) if live else (0.0, 0.0, 0.0)
        # Stage: velocity servo with the M75's speed and acceleration limits.
        st = self.config.stage
        v_goal = _clip(v0, st.max_speed_m_s)
        acc = _clip((v_goal - self.qd[0]) / p.stage_time_constant_s, st.max_accel_m_s2)
        self.qd[0] += acc * dt
        self.q[0] += self.qd[0] * dt
        self.effort[0] = st.moving_mass_kg * (acc + 9.81)
        # Joints: module velocity loops limited by the torque-speed line, arm inertia.
        w1, w2 = float(self.qd[1]), float(self.qd[2])
        k1, k2 = p.velocity_loop_gain_nm_s
        # A stopping drive brakes as hard as it can: its peak torque (and its stiffest loop).
        brake = (self._tau_peak[0], self._tau_peak[1]) if self.braking else (None, None)
        if self.braking:
            k1, k2 = p.brake_gain_nm_s
        tau1 = clip_torque(k1 * (v1 - w1), w1, self._tau_m[0], self._w_m[0], brake[0])
        tau2 = clip_torque(k2 * (v2 - w2), w2, self._tau_m[1], self._w_m[1], brake[1])
        (m11, m12), (_, m22) = self._dyn.mass_matrix(float(self.q[2]))
        c1, c2 = self._dyn.coriolis(float(self.q[2]), w1, w2)
        r1 = tau1 - c1 - p.joint_friction_nm_s * w1
        r2 = tau2 - c2 - p.joint_friction_nm_s * w2
        det = m11 * m22 - m12 * m12
        a1, a2 = (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det
        if self.fault_active("motor_stall"):
            a1, a2, w2 = r1 / m11, 0.0, 0.0  # joint 2 jammed: no motion whatever the torque
        w1, w2 = w1 + a1 * dt, w2 + a2 * dt
        self.qd[1], self.qd[2] = w1, w2
        self.q[1] += w1 * dt
        self.q[2] += w2 * dt
        self.effort[1], self.effort[2] = tau1, tau2
        self._step_plunger(dt)

    def _captured_stalk(self) -> int | None:
        """The stalk the closing fingers sweep into the v-block, if any (the capture range of
        :class:`hardware.config.GripperParams`): the nearest one whose axis lies in the open
        mouth, in the gripper's frame (u out along link 2, v sideways)."""
        cfg, g = self.config, self.config.gripper
        tool = kin.forward(cfg.arm, cfg.stage, self.q)
        u = tool[:2] - kin.elbow_position(cfg.arm, self.q)
        u /= np.linalg.norm(u)
        best, best_off = None, math.inf
        for i, s in enumerate(self.stalks):
            xy = s.axis_xy_at(float(tool[2]))
            if xy is None:
                continue
            rel = xy - tool[:2]
            along, side = float(rel @ u), abs(float(rel[0] * u[1] - rel[1] * u[0]))
            slack = g.open_gap_m / 2.0 - s.radius_m - g.capture_margin_m
            inside = -g.capture_margin_m <= along <= g.capture_depth_m and side <= slack
            off = float(np.hypot(along, side))
            if inside and off < best_off:
                best, best_off = i, off
        return best

    def _captured_leaf(self) -> int | None:
        """A leaf blade through the open fingers at the tool, if any."""
        cfg = self.config
        tool = kin.forward(cfg.arm, cfg.stage, self.q)
        slack = cfg.gripper.open_gap_m / 2.0 - cfg.gripper.capture_margin_m
        near = [(leaf.distance_m(tool), i) for i, leaf in enumerate(self.leaves)]
        near = [(d, i) for d, i in near if d <= slack]
        return min(near)[1] if near else None

    @property
    def gripping(self) -> bool:
        return self.stalk is not None or self.leaf is not None

    def _grip(self) -> None:
        """The fingers start closing: find what they will close on (a stalk before a leaf)."""
        g, p = self.config.gripper, self.params
        self.stalk = self._captured_stalk()
        self.leaf = None if self.stalk is not None else self._captured_leaf()
        if self.stalk is not None:
            self.last_gripped = self.stalk
            s = self.stalks[self.stalk]
            d = 2.0 * s.radius_m + p.diameter_noise_sd_m * self.rng.standard_normal()
            mean_strength = s.rind_strength_n
        elif self.leaf is not None:
            leaf = self.leaves[self.leaf]
            d, mean_strength = 2.0 * leaf.thickness_m, leaf.strength_n  # folded in two
        else:
            return
        self.contact_p = (g.open_gap_m - d) / g.gap_per_travel
        cv = p.rind_strength_cv * self.rng.standard_normal()
        self.strength = mean_strength * max(0.2, 1.0 + cv)
        self.broken = False

    def _step_plunger(self, dt: float) -> None:
        g, p = self.config.gripper, self.params
        live = self.t - self.p_cmd_t <= p.command_lifetime_s
        v_goal = _clip(self.p_target if live else 0.0, g.max_speed_m_s)
        if not self.gripping and v_goal > 0.0 and self.p < 1e-3:
            self._grip()
        limit = g.open_gap_m / g.gap_per_travel  # fingers shut on nothing
        force = 0.0
        if self.gripping:
            if self.fault == "vblock_stuck":
                limit = self.contact_p  # the v-block cannot slide: the fingers jam
            else:
                depth = self.p - self.contact_p - g.switch_travel_m - g.needle_standoff_m
                limit = self.contact_p + g.switch_travel_m + g.needle_standoff_m + g.needle_length_m
                force = rind_force(
                    depth, self.strength, p.rind_break_depth_m, self.broken, p.pith_fraction
                )
                if not self.broken and force >= self.strength:
                    self.broken = True
        self.needle_force = force
        v_free = g.max_speed_m_s * max(0.0, 1.0 - force / g.stall_force_n)
        v_goal = min(v_goal, v_free)
        self.pd += (v_goal - self.pd) * min(1.0, dt / p.plunger_time_constant_s)
        self.p += self.pd * dt
        if self.p >= limit:
            self.p, self.pd = limit, min(self.pd, 0.0)
        if self.p <= 0.0:
            self.p, self.pd = 0.0, max(self.pd, 0.0)
        if self.gripping and self.pd < 0.0 and self.p < self.contact_p - 1e-4:
            self.stalk, self.leaf, self.contact_p, self.broken = None, None, math.nan, False
        self._sample_loadcell()

    def _noise(self) -> float:
        if not self._noise_buf:
            self._noise_buf = self.rng.standard_normal(4096).tolist()
        return self._noise_buf.pop()

    def _sample_loadcell(self) -> None:
        lc = self.config.loadcell
        f = self.needle_force + lc.noise_sd_n * self._noise() + self._offset_n
        if self.fault_active("loadcell_saturation") and self.needle_force > 0.0:
            f = lc.full_scale_n
        f = _clip(round(f / lc.resolution_n) * lc.resolution_n, lc.full_scale_n)
        self._samples_t.append(self.t)
        self._samples_f.append(f)

    @property
    def vblock_closed(self) -> bool:
        g = self.config.gripper
        if not self.gripping or self.fault == "vblock_stuck":
            return False
        return self.p >= self.contact_p + g.switch_travel_m

    def close(self) -> None:
        self.v_target[:] = 0.0
        self.p_target = 0.0


def _clip(v: float, limit: float) -> float:
    return -limit if v < -limit else (limit if v > limit else v)


class _Joints:
    def __init__(self, sim: SimRobot) -> None:
        self._sim = sim

    @property
    def size(self) -> int:
        return 2

    def read(self) -> JointFeedback:
        s = self._sim
        noise = s.params.encoder_noise_rad * s.rng.standard_normal(2)
        pos = s.q[1:] + noise
        if s.fault_active("encoder_dropout"):
            pos = np.array([pos[0], np.nan])
        return JointFeedback(s.t, pos, s.qd[1:].copy(), s.effort[1:].copy())

    def feedback(self, timeout_s: float) -> JointFeedback | None:
        with self._sim._lock:
            self._sim.sync()
            if self._sim._frozen is not None:
                return self._sim._frozen[0]
            return self.read()

    def command(self, velocity_rad_s: np.ndarray, position_rad: np.ndarray | None = None) -> None:
        self._send(np.asarray(velocity_rad_s, dtype=np.float64), braking=False)

    def stop(self) -> None:
        """Zero velocity at the drives' peak braking torque (the e-stop path)."""
        self._send(np.zeros(2), braking=True)

    def _send(self, velocity_rad_s: np.ndarray, braking: bool) -> None:
        s = self._sim
        with s._lock:
            s.sync()
            if s.fault_active("comm_timeout"):
                return  # lost on the wire
            s.v_target[1:] = velocity_rad_s
            s.braking = braking
            s.cmd_t = s.t
            s.commands.append((s.clock.now(), velocity_rad_s.copy()))


class _Stage:
    def __init__(self, sim: SimRobot) -> None:
        self._sim = sim

    def read(self) -> AxisFeedback:
        s = self._sim
        return AxisFeedback(s.t, float(s.q[0]), float(s.qd[0]), float(s.effort[0]))

    def feedback(self, timeout_s: float) -> AxisFeedback | None:
        self._sim.sync()
        if self._sim._frozen is not None:
            return self._sim._frozen[1]
        return self.read()

    def command(self, velocity_m_s: float) -> None:
        s = self._sim
        s.sync()
        if s.fault_active("comm_timeout"):
            return
        s.v_target[0] = velocity_m_s
        s.cmd_t = s.t


class _Plunger:
    def __init__(self, sim: SimRobot) -> None:
        self._sim = sim

    def feedback(self, timeout_s: float) -> AxisFeedback | None:
        s = self._sim
        s.sync()
        res = s.config.gripper.encoder_resolution_m
        return AxisFeedback(s.t, round(s.p / res) * res, s.pd, s.needle_force)

    def command(self, velocity_m_s: float) -> None:
        s = self._sim
        s.sync()
        s.p_target = float(velocity_m_s)
        s.p_cmd_t = s.t


class _VBlock:
    def __init__(self, sim: SimRobot) -> None:
        self._sim = sim

    def closed(self) -> bool:
        self._sim.sync()
        return self._sim.vblock_closed


class _LoadCell:
    def __init__(self, sim: SimRobot) -> None:
        self._sim = sim

    def read(self) -> ForceSamples:
        s = self._sim
        with s._lock:
            s.sync()
            out = ForceSamples(np.asarray(s._samples_t), np.asarray(s._samples_f))
            s._samples_t, s._samples_f = [], []
        return out

    def zero(self) -> None:
        s = self._sim
        s.sync()
        s._offset_n = 0.0
