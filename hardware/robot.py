"""The robot: a backend driven through the supervisor and the axis controllers at 250 Hz.

:class:`Robot` owns the control loop. Each period it reads joint and stage feedback and the
load cell, lets the supervisor check them, runs the controllers on the current reference (or
commands zero velocity when motion is not allowed) and sleeps until the next period on its
clock. :meth:`Robot.estop` may be called from any thread and commands zero velocity at once.

The operator heartbeat: with ``auto_heartbeat`` (scripts, the CLI, tests) the loop itself is
the operator; a console passes ``auto_heartbeat=False`` and calls :meth:`Robot.heartbeat` from
its client's keep-alive, so motion stops when the browser goes silent.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hardware.clock import Clock
from hardware.config import RobotConfig
from hardware.control import AxisController
from hardware.controller.loop_stats import LoopStats
from hardware.interfaces import Backend
from hardware.supervisor import Supervisor
from hardware.trajectory import Segment
from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, check, report


@dataclass
class Phase:
    name: str
    t_start: float
    t_end: float


@dataclass
class TickLog:
    """Per-period record (kept for benchmarks and tests)."""

    t_s: list[float] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    qd: list[np.ndarray] = field(default_factory=list)
    v_cmd: list[np.ndarray] = field(default_factory=list)
    late_s: list[float] = field(default_factory=list)


class Robot:
    def __init__(
        self,
        backend: Backend,
        config: RobotConfig,
        clock: Clock,
        *,
        auto_heartbeat: bool = True,
        log: bool = False,
    ) -> None:
        self.backend = backend
        self.config = config
        self.clock = clock
        self.period_s = config.period_s
        self.supervisor = Supervisor(clock)
        self.supervisor.configure(config)
        self.controller = AxisController(config.gains, np.asarray(config.velocity_limits()))
        self.auto_heartbeat = auto_heartbeat
        self.q = np.full(3, np.nan)
        self.qd = np.zeros(3)
        self.effort = np.zeros(3)
        self.q_ref = np.full(3, np.nan)
        self.qd_ref = np.zeros(3)
        self.v_cmd = np.zeros(3)
        self.plunger_velocity_m_s = 0.0
        self._recording: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._joint_recording: list[tuple[float, np.ndarray]] | None = None
        self.phases: list[Phase] = []
        self.log = TickLog() if log else None
        self._lock = threading.RLock()
        self._next_t = clock.now()
        self.loop = LoopStats(config.gains.deadline_tolerance_s)
        self.on_tick: Callable[[], None] | None = None
        """Called at the end of every period, before the loop sleeps (the controller publishes
        its state from here); it must be quick."""

    # -- state ---------------------------------------------------------------------------
    def _read(self) -> float:
        """Read joint and stage feedback into ``q``/``qd``; return the oldest timestamp."""
        b, timeout = self.backend, self.config.supervisor.feedback_timeout_s
        jf, sf = b.joints.feedback(timeout), b.stage.feedback(timeout)
        if jf is None or sf is None:
            self.q = np.full(3, np.nan)
            return -np.inf
        self.q = np.array([sf.position_m, *jf.position_rad])
        self.qd = np.array([sf.velocity_m_s, *jf.velocity_rad_s])
        self.effort = np.array([sf.force_n, *jf.effort_nm])
        return min(jf.t_s, sf.t_s)

    def read_state(self) -> np.ndarray:
        """Read feedback now (no command); the measured joint vector (3,)."""
        with self._lock:
            self._read()
            return self.q.copy()

    def activate(self) -> None:
        """Bumpless activation: the reference starts at the measured position."""
        with self._lock:
            t_fb = self._read()
            if not np.isfinite(self.q).all() or self.clock.now() - t_fb > 1.0:
                raise StalkbotError("cannot activate: no valid feedback from the robot")
            self.q_ref = self.controller.activate(self.q)
            self.qd_ref = np.zeros(3)
            self.supervisor.activate()
            # A loop that was not running starts its grid now; one that runs keeps its grid.
            if self.clock.now() - self._next_t > self.period_s:
                self._next_t = self.clock.now()
                self.loop.pause()

    def start_recording(self) -> None:
        """Keep the load-cell samples from now on (the supervisor checks them regardless)."""
        self._recording = []

    def recorded(self, since: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """Chunks of (times, forces) recorded so far, from chunk ``since``."""
        return [] if self._recording is None else self._recording[since:]

    def stop_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """Stop keeping samples; all of them as (times s, forces N)."""
        chunks, self._recording = self._recording or [], None
        if not chunks:
            return np.zeros(0), np.zeros(0)
        return np.concatenate([c[0] for c in chunks]), np.concatenate([c[1] for c in chunks])

    def start_joint_recording(self) -> None:
        """Keep the measured joint vector of every control period from now on."""
        self._joint_recording = []

    def stop_joint_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """Stop keeping joint states; all of them as (times s (T,), joint vectors (T, 3):
        stage z m, theta1 rad, theta2 rad), on the clock the load-cell times use."""
        rows, self._joint_recording = self._joint_recording or [], None
        if not rows:
            return np.zeros(0), np.zeros((0, 3))
        return np.array([t for t, _ in rows]), np.stack([q for _, q in rows])

    def heartbeat(self) -> None:
        self.supervisor.heartbeat()

    def estop(self, detail: str = "") -> None:
        """Latch the e-stop and command zero velocity immediately (any thread)."""
        with self._lock:
            self.supervisor.estop(detail)
            self._command_zero()

    def _command_zero(self) -> None:
        self.v_cmd = np.zeros(3)
        self.plunger_velocity_m_s = 0.0
        self.controller.reset()
        self.backend.joints.stop()
        self.backend.stage.command(0.0)
        self.backend.plunger.command(0.0)

    # -- the loop ------------------------------------------------------------------------
    def tick(self) -> bool:
        """One control period; returns whether motion is still allowed."""
        t_wake = self.clock.now()
        self.loop.tick(t_wake, t_wake - self._next_t)
        with self._lock:
            t_fb = self._read()
            now = self.clock.now()
            if self.auto_heartbeat:
                self.supervisor.heartbeat()
            self.supervisor.check(now, self.q, self.qd, self.effort, self.v_cmd, t_fb)
            samples = self.backend.loadcell.read()
            if samples.force_n.size:
                if self._recording is not None:
                    self._recording.append((samples.t_s, samples.force_n))
                self.supervisor.check_force(float(np.max(np.abs(samples.force_n))))
            if self._joint_recording is not None:
                self._joint_recording.append((now, self.q.copy()))
            allowed = self.supervisor.motion_allowed
            if allowed:
                self.v_cmd = self.controller.update(
                    self.q_ref, self.qd_ref, self.q, self.qd, self.period_s
                )
                b = self.backend
                b.joints.command(self.v_cmd[1:], self.q_ref[1:])
                b.stage.command(float(self.v_cmd[0]))
                b.plunger.command(self.plunger_velocity_m_s)
            else:
                self._command_zero()
            if self.log is not None:
                self.log.t_s.append(t_wake)
                self.log.late_s.append(t_wake - self._next_t)
                self.log.q.append(self.q.copy())
                self.log.qd.append(self.qd.copy())
                self.log.v_cmd.append(self.v_cmd.copy())
        if self.on_tick is not None:
            self.on_tick()
        # Absolute deadlines on a fixed grid, so the rate never drifts. A period that ran late
        # is followed at once by the next (short) one; deadlines missed by more than a whole
        # period are skipped, not made up in a burst.
        self._next_t += self.period_s
        behind = self.clock.now() - self._next_t
        if behind > self.period_s:
            skip = math.floor(behind / self.period_s)
            self._next_t += skip * self.period_s
            self.loop.skip(skip)
        self.clock.sleep_until(self._next_t)
        return allowed

    def hold(self, duration_s: float, cancel: CancelToken | None = None) -> bool:
        """Hold the current reference for ``duration_s``."""
        t_end = self.clock.now() + duration_s
        self.qd_ref = np.zeros(3)
        while self.clock.now() < t_end:
            check(cancel)
            if not self.tick():
                return False
        return True

    def follow(
        self,
        segment: Segment,
        *,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> bool:
        """Track ``segment``, then settle on its end (unless the next segment carries on from
        it mid-motion); False if motion was stopped."""
        t0 = self.clock.now()
        start = len(self.phases)
        self.phases.append(Phase(segment.name, t0, t0))
        ok = True
        while (t := self.clock.now() - t0) < segment.duration_s:
            check(cancel)
            self.q_ref, self.qd_ref = segment.sample(t)
            report(progress, t / max(segment.duration_s, 1e-9), segment.name)
            if not self.tick():
                ok = False
                break
        if ok and segment.settle:
            ok = self._settle(segment.q1, cancel)
        self.phases[start].t_end = self.clock.now()
        return ok

    def _settle(self, q_goal: np.ndarray, cancel: CancelToken | None) -> bool:
        tp = self.config.trajectory
        self.q_ref, self.qd_ref = np.asarray(q_goal, dtype=np.float64), np.zeros(3)
        tol = np.array([tp.settle_tolerance_m, tp.settle_tolerance_rad, tp.settle_tolerance_rad])
        t_end = self.clock.now() + tp.settle_timeout_s
        while self.clock.now() < t_end:
            check(cancel)
            if not self.tick():
                return False
            if (np.abs(self.q - q_goal) <= tol).all() and (
                np.abs(self.qd) <= tp.settle_speed_rad_s
            ).all():
                return True
        return True  # still within the PID's reach; the supervisor judges real trouble

    def wind_down(self, duration_s: float) -> None:
        """Keep commanding zero for ``duration_s`` after a stop, so the machine comes to rest
        under the loop's watch."""
        t_end = self.clock.now() + duration_s
        while self.clock.now() < t_end:
            self.tick()

    def stop(self) -> None:
        """Stop motion normally (not a fault): zero velocity and deactivate."""
        with self._lock:
            self.supervisor.deactivate()
            self._command_zero()

    def final_state(self) -> dict[str, list[float]]:
        with self._lock:
            self._read()
            return {
                "positions": [float(v) for v in self.q],
                "velocities": [float(v) for v in self.qd],
            }
