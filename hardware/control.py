"""Axis controllers (thesis section 4.4): PID on joint position error producing a velocity
command (velocity proportional to position error) at 250 Hz, and PI for the stage.

One vectorised controller runs all three axes (stage, joint 1, joint 2); the stage's derivative
gain is zero, making it the PI of the thesis. Anti-windup: the integrator is clamped and frozen
while the output saturates in the direction of the error. Integrators reset whenever the robot
stops, and :meth:`AxisController.activate` takes the measured state as the reference so
nothing jumps on activation (bumpless transfer).
"""

from __future__ import annotations

import numpy as np

from hardware.config import GainParams


class AxisController:
    """v_cmd = ff * qd_ref + kp e + ki int(e) + kd (qd_ref - qd), clipped to ``v_limit``."""

    def __init__(self, gains: GainParams, v_limit: np.ndarray) -> None:
        self.kp = np.asarray(gains.kp_1_s, dtype=np.float64)
        self.ki = np.asarray(gains.ki_1_s2, dtype=np.float64)
        self.kd = np.asarray(gains.kd, dtype=np.float64)
        self.i_limit = np.asarray(gains.integral_limit, dtype=np.float64)
        self.ff = 1.0 if gains.velocity_feedforward else 0.0
        self.v_limit = np.asarray(v_limit, dtype=np.float64)
        self.integral = np.zeros_like(self.kp)
        self.hold = np.full_like(self.kp, np.nan)

    def reset(self) -> None:
        """Clear the integrators (called whenever motion stops)."""
        self.integral[:] = 0.0

    def activate(self, q_measured: np.ndarray) -> np.ndarray:
        """Bumpless activation: hold the measured position, integrators cleared."""
        self.reset()
        self.hold = np.array(q_measured, dtype=np.float64)
        return self.hold.copy()

    def update(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        q: np.ndarray,
        qd: np.ndarray,
        dt_s: float,
    ) -> np.ndarray:
        e = q_ref - q
        raw = self.ff * qd_ref + self.kp * e + self.ki * self.integral + self.kd * (qd_ref - qd)
        saturated = np.abs(raw) >= self.v_limit
        # Anti-windup: integrate only when not pushing further into saturation.
        grow = ~saturated | (np.sign(e) != np.sign(raw))
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(self.ki > 0, self.i_limit / self.ki, 0.0)
        self.integral = np.clip(self.integral + np.where(grow, e * dt_s, 0.0), -bound, bound)
        return np.clip(raw, -self.v_limit, self.v_limit)
