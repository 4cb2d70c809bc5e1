"""HEBI X5 joint group backend (optional extra ``hebi``: ``pip install 'stalkbot[hebi]'``).

Modules are found by family and names through ``hebi.Lookup``. Feedback arrives on HEBI's own
thread at ``feedback_rate_hz`` and is cached, so the 250 Hz loop never blocks on it. Limits
(position, velocity, effort) and the M-stop strategy are written to the modules when the group
is opened, and ``command_lifetime`` makes the modules themselves stop executing a command the
PC has not renewed in time (a hardware-side watchdog). The modules run velocity commands; with
``send_position`` they also get the trajectory's position reference, which the module's own
position loop tracks (and which ``hebi.util.create_imitation_group`` echoes as feedback).
"""

from __future__ import annotations

import threading
from types import ModuleType
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware.clock import Clock
from hardware.config import X5_MOTORS, RobotConfig
from hardware.interfaces import JointFeedback
from pipeline.errors import StalkbotError


class HebiParams(BaseModel):
    """How to find and configure the modules. Gains None = keep the modules' own."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    family: str = "Stalkbot"
    names: tuple[str, str] = ("J1_shoulder", "J2_elbow")
    lookup_timeout_s: float = Field(default=2.0, gt=0.0)
    feedback_rate_hz: float = Field(default=500.0, gt=0.0, description="2x the control rate")
    command_lifetime_s: float = Field(default=0.1, gt=0.0)
    send_position: bool = True
    mstop_strategy: Literal["Disabled", "MotorOff", "HoldPosition"] = "HoldPosition"
    velocity_gains: tuple[float, float, float] | None = Field(
        default=None, description="module velocity loop (kp, ki, kd)"
    )


def require_hebi() -> ModuleType:
    """The ``hebi`` module, or a clear error naming the missing extra."""
    try:
        import hebi
    except ImportError as exc:
        raise StalkbotError(
            "the HEBI backend needs the optional extra 'hebi' (hebi-py): "
            "pip install 'stalkbot[hebi]'"
        ) from exc
    return hebi


class HebiJointGroup:
    """The arm's joints on HEBI modules; implements :class:`hardware.interfaces.JointGroup`."""

    def __init__(
        self, group: Any, config: RobotConfig, clock: Clock, params: HebiParams | None = None
    ) -> None:
        hebi = require_hebi()
        self.params = p = params or HebiParams()
        self._group = group
        self._clock = clock
        n = group.size
        if n != 2:
            raise StalkbotError(f"the arm needs 2 HEBI modules, the group has {n}")
        self._cmd = hebi.GroupCommand(n)
        self._lock = threading.Lock()
        self._latest: JointFeedback | None = None
        group.feedback_frequency = p.feedback_rate_hz
        group.command_lifetime = round(p.command_lifetime_s * 1000)  # milliseconds
        self._write_settings(hebi, config)
        group.add_feedback_handler(self._on_feedback)

    @classmethod
    def connect(
        cls, config: RobotConfig, clock: Clock, params: HebiParams | None = None
    ) -> HebiJointGroup:
        """Look the modules up on the network by family and names."""
        hebi = require_hebi()
        p = params or HebiParams()
        lookup = hebi.Lookup()
        group = lookup.get_group_from_names(
            [p.family], list(p.names), timeout_ms=int(p.lookup_timeout_s * 1000)
        )
        if group is None:
            raise StalkbotError(
                f"no HEBI modules {list(p.names)} of family {p.family!r} answered within "
                f"{p.lookup_timeout_s} s: check power, network and the names in HebiParams"
            )
        return cls(group, config, clock, p)

    def _write_settings(self, hebi: ModuleType, config: RobotConfig) -> None:
        arm = config.arm
        cmd = hebi.GroupCommand(self._group.size)
        cmd.position_limit_min = [arm.theta1_min_rad, arm.theta2_min_rad]
        cmd.position_limit_max = [arm.theta1_max_rad, arm.theta2_max_rad]
        v = np.asarray(arm.velocity_limit_rad_s)
        cmd.velocity_limit_min, cmd.velocity_limit_max = list(-v), list(v)
        # The modules may use their peak torque (braking to a stop); the supervisor keeps
        # planned motion within the continuous torque.
        tau = np.array([X5_MOTORS[m].peak_torque_nm for m in arm.motors])
        cmd.effort_limit_min, cmd.effort_limit_max = list(-tau), list(tau)
        cmd.mstop_strategy = self.params.mstop_strategy
        if self.params.velocity_gains is not None:
            kp, ki, kd = self.params.velocity_gains
            cmd.velocity_kp, cmd.velocity_ki, cmd.velocity_kd = [kp] * 2, [ki] * 2, [kd] * 2
        if not self._group.send_command_with_acknowledgement(cmd, timeout_ms=500):
            raise StalkbotError("the HEBI modules did not acknowledge their limits and gains")

    def _on_feedback(self, fbk: Any) -> None:
        fb = JointFeedback(
            self._clock.now(),
            np.array(fbk.position, dtype=np.float64),
            np.array(fbk.velocity, dtype=np.float64),
            np.array(fbk.effort, dtype=np.float64),
        )
        with self._lock:
            self._latest = fb

    @property
    def size(self) -> int:
        return int(self._group.size)

    def feedback(self, timeout_s: float) -> JointFeedback | None:
        """The latest feedback; waits up to ``timeout_s`` for the first one."""
        t_end = self._clock.now() + timeout_s
        while True:
            with self._lock:
                latest = self._latest
            if latest is not None or self._clock.now() >= t_end:
                return latest
            self._clock.sleep_until(self._clock.now() + 0.0005)

    def command(self, velocity_rad_s: np.ndarray, position_rad: np.ndarray | None = None) -> None:
        cmd = self._cmd
        cmd.velocity = np.asarray(velocity_rad_s, dtype=np.float64)
        if self.params.send_position and position_rad is not None:
            cmd.position = np.asarray(position_rad, dtype=np.float64)
        else:
            cmd.position = np.full(self.size, np.nan)  # NaN: no position command
        self._group.send_command(cmd)

    def stop(self) -> None:
        """Zero velocity, holding the last measured position (the e-stop path): the module's
        own loops brake as hard as its effort limit (the peak torque) lets them."""
        with self._lock:
            latest = self._latest
        hold = latest.position_rad if latest is not None else None
        self.command(np.zeros(self.size), hold)

    def close(self) -> None:
        self._group.clear_feedback_handlers()
