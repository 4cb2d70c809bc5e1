"""The safety supervisor: a state machine every motion goes through.

States: ``unconfigured -> inactive -> active -> fault | estopped``. Motion is allowed only in
``active``. An e-stop latches: only :meth:`Supervisor.reset` leaves ``estopped`` (or ``fault``),
back to ``inactive``, and activation is a separate, explicit step. Checks each control period:
operator heartbeat (watchdog), stale or non-finite feedback, joint/stage position limits,
velocity and effort limits, stall (effort high, no motion) and needle over-force. Every
transition is an :class:`Event` with a timestamp from the robot's clock.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np

from hardware.clock import Clock
from hardware.config import X5_MOTORS, RobotConfig
from hardware.faults import SUPERVISOR_FAULTS
from pipeline.errors import StalkbotError


class State(StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    ESTOPPED = "estopped"


@dataclass(frozen=True)
class Event:
    """A state transition or a fault: ``name`` says what happened (a fault's name, 'estop',
    'reset', 'activate', ...)."""

    t_s: float
    name: str
    from_state: str
    to_state: str
    detail: str = ""

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


class Supervisor:
    """Thread-safe: the console may call :meth:`estop` and :meth:`heartbeat` from any thread."""

    def __init__(self, clock: Clock, watchdog: bool = True) -> None:
        self._clock = clock
        self._lock = threading.RLock()
        self._state = State.UNCONFIGURED
        self._config: RobotConfig | None = None
        self.events: list[Event] = []
        self.watchdog = watchdog
        self._last_heartbeat = clock.now()
        self._stall_since: np.ndarray = np.full(3, np.nan)

    # -- state machine -------------------------------------------------------------------
    @property
    def state(self) -> State:
        with self._lock:
            return self._state

    @property
    def motion_allowed(self) -> bool:
        return self.state is State.ACTIVE

    @property
    def fault_name(self) -> str | None:
        """The name of the fault or e-stop that stopped the robot, if it is stopped."""
        with self._lock:
            if self._state not in (State.FAULT, State.ESTOPPED):
                return None
            return next(
                (e.name for e in reversed(self.events) if e.to_state == self._state.value), None
            )

    @property
    def fault_detail(self) -> str:
        """What the fault or e-stop that stopped the robot said (empty when not stopped)."""
        with self._lock:
            if self._state not in (State.FAULT, State.ESTOPPED):
                return ""
            return next(
                (e.detail for e in reversed(self.events) if e.to_state == self._state.value), ""
            )

    def _go(self, to: State, name: str, detail: str = "") -> None:
        ev = Event(self._clock.now(), name, self._state.value, to.value, detail)
        self._state = to
        self.events.append(ev)

    def configure(self, config: RobotConfig) -> None:
        with self._lock:
            if self._state is not State.UNCONFIGURED:
                raise StalkbotError(f"cannot configure: supervisor is {self._state.value}")
            self._config = config
            self._go(State.INACTIVE, "configure")

    def activate(self) -> None:
        """inactive -> active. Refused from any other state (a latched e-stop needs reset)."""
        with self._lock:
            if self._state is not State.INACTIVE:
                raise StalkbotError(
                    f"cannot activate: supervisor is {self._state.value}"
                    + (
                        "; call reset() first"
                        if self._state in (State.FAULT, State.ESTOPPED)
                        else ""
                    )
                )
            self._last_heartbeat = self._clock.now()
            self._stall_since[:] = np.nan
            self._go(State.ACTIVE, "activate")

    def deactivate(self) -> None:
        with self._lock:
            if self._state is State.ACTIVE:
                self._go(State.INACTIVE, "deactivate")

    def estop(self, detail: str = "") -> None:
        """Latch the e-stop from any state."""
        with self._lock:
            if self._state is not State.ESTOPPED:
                self._go(State.ESTOPPED, "estop", detail)

    def fault(self, name: str, detail: str = "") -> None:
        """Enter the fault state (an e-stop stays an e-stop; a first fault is kept)."""
        if name not in SUPERVISOR_FAULTS:
            raise ValueError(f"unknown fault name {name!r}; known: {SUPERVISOR_FAULTS}")
        with self._lock:
            if self._state in (State.ACTIVE, State.INACTIVE):
                self._go(State.FAULT, name, detail)

    def reset(self) -> None:
        """The only way out of fault or estopped: back to inactive."""
        with self._lock:
            if self._state in (State.FAULT, State.ESTOPPED):
                self._go(State.INACTIVE, "reset")

    def heartbeat(self) -> None:
        with self._lock:
            self._last_heartbeat = self._clock.now()

    def heartbeat_age_s(self) -> float:
        """Seconds since the operator's last heartbeat (or the last activation)."""
        with self._lock:
            return self._clock.now() - self._last_heartbeat

    # -- checks --------------------------------------------------------------------------
    def check(
        self,
        t_s: float,
        q: np.ndarray,
        qd: np.ndarray,
        effort: np.ndarray,
        v_cmd: np.ndarray,
        feedback_t_s: float,
    ) -> None:
        """Check one period's feedback (stage, joint 1, joint 2); fault on the first problem."""
        with self._lock:
            if self._state is not State.ACTIVE or self._config is None:
                return
            problem = self._problem(t_s, q, qd, effort, v_cmd, feedback_t_s)
            if problem is not None:
                self._go(State.FAULT, *problem)

    def check_force(self, force_n: float) -> None:
        """Needle force: saturation of the load cell, then over-force."""
        with self._lock:
            if self._state is not State.ACTIVE or self._config is None:
                return
            lc, sp = self._config.loadcell, self._config.supervisor
            if abs(force_n) >= lc.full_scale_n - 0.5 * lc.resolution_n:
                self._go(State.FAULT, "loadcell_saturation", f"load cell at {force_n:.2f} N")
            elif abs(force_n) > sp.needle_max_force_n:
                self._go(State.FAULT, "needle_overforce", f"needle force {force_n:.1f} N")

    def _problem(
        self,
        t_s: float,
        q: np.ndarray,
        qd: np.ndarray,
        effort: np.ndarray,
        v_cmd: np.ndarray,
        feedback_t_s: float,
    ) -> tuple[str, str] | None:
        cfg = self._config
        assert cfg is not None
        sp, arm, st = cfg.supervisor, cfg.arm, cfg.stage
        if self.watchdog and t_s - self._last_heartbeat > sp.heartbeat_timeout_s:
            return (
                "heartbeat_timeout",
                f"no operator heartbeat for {t_s - self._last_heartbeat:.3f} s",
            )
        if t_s - feedback_t_s > sp.feedback_timeout_s:
            return "comm_timeout", f"feedback {t_s - feedback_t_s:.3f} s old"
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            bad = [i for i in range(3) if not (np.isfinite(q[i]) and np.isfinite(qd[i]))]
            return "encoder_dropout", f"non-finite feedback on axis {bad}"
        lo = np.array(
            [
                st.min_z_m - sp.stage_limit_margin_m,
                arm.theta1_min_rad - sp.joint_limit_margin_rad,
                arm.theta2_min_rad - sp.joint_limit_margin_rad,
            ]
        )
        hi = np.array(
            [
                st.max_z_m + sp.stage_limit_margin_m,
                arm.theta1_max_rad + sp.joint_limit_margin_rad,
                arm.theta2_max_rad + sp.joint_limit_margin_rad,
            ]
        )
        out = np.flatnonzero((q < lo) | (q > hi))
        if out.size:
            return "joint_limit", f"axis {int(out[0])} at {q[out[0]]:.4f} outside its limits"
        vmax = np.asarray(cfg.velocity_limits()) * sp.velocity_margin
        fast = np.flatnonzero(np.abs(qd) > vmax)
        if fast.size:
            return "velocity_limit", f"axis {int(fast[0])} at {qd[fast[0]]:.3f} /s"
        tau = np.array([X5_MOTORS[m].continuous_torque_nm for m in arm.motors])
        if np.isfinite(effort[1:]).all():
            hot = np.flatnonzero(np.abs(effort[1:]) > tau * sp.effort_limit_fraction)
            if hot.size:
                return (
                    "effort_limit",
                    f"joint {int(hot[0]) + 1} effort {effort[1 + hot[0]]:.2f} N m",
                )
            stalled = (
                (np.abs(effort[1:]) > tau * sp.stall_effort_fraction)
                & (np.abs(qd[1:]) < sp.stall_speed_rad_s)
                & (np.abs(v_cmd[1:]) > sp.stall_speed_rad_s)
            )
            since = self._stall_since[1:]
            since[~stalled] = np.nan
            since[stalled & np.isnan(since)] = t_s
            long = np.flatnonzero(stalled & (t_s - since >= sp.stall_time_s))
            if long.size:
                return "motor_stall", f"joint {int(long[0]) + 1}: full effort, no motion"
        return None
