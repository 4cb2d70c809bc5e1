"""Physical models of the simulation: the HEBI X5 motor (Appendix A), the two-link arm's
inertia (point masses and rods), the M75 stage (Appendix D), the ball-screw plunger and the
rind (section 4.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hardware.config import X5_MOTORS, ArmParams


def clip_torque(
    tau: float, w: float, tau_m: float, w_m: float, tau_brake: float | None = None
) -> float:
    """Clip a torque demand at speed ``w`` to Appendix A's line tau = tau_m - (tau_m / w_m) w
    (and its mirror for negative torque). Torque against the motion (braking) is not limited
    by the back EMF; it is capped at ``tau_brake`` (default: the continuous torque ``tau_m``;
    the drive's peak torque when it stops on an e-stop)."""
    cap = tau_m if tau_brake is None else tau_brake
    hi = tau_m * min(1.0, max(0.0, 1.0 - w / w_m))
    lo = -tau_m * min(1.0, max(0.0, 1.0 + w / w_m))
    if w > 0.0:
        lo = -cap
    elif w < 0.0:
        hi = cap
    return lo if tau < lo else (hi if tau > hi else tau)


@dataclass(frozen=True)
class ArmDynamics:
    """Horizontal planar RR arm: link 1 a rod with the elbow module at its tip; link 2 a rod
    with the end effector at its tip (Appendix A's point mass and rod). No gravity torque."""

    arm: ArmParams

    def mass_matrix(self, t2: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """((M11, M12), (M21, M22)) at elbow angle ``t2``."""
        i1, i2c, m2, lc2 = self._constants
        l1 = self.arm.link1_length_m
        c2 = math.cos(t2)
        m11 = i1 + i2c + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2)
        m12 = i2c + m2 * (lc2 * lc2 + l1 * lc2 * c2)
        m22 = i2c + m2 * lc2 * lc2
        return (m11, m12), (m12, m22)

    @cached_property
    def _constants(self) -> tuple[float, float, float, float]:
        """(I1 about joint 1, I2 about its centre of mass, m2, joint 2 to m2's centre)."""
        a = self.arm
        l1, l2 = a.link1_length_m, a.link2_length_m
        m_elbow = X5_MOTORS[a.motors[1]].mass_kg
        i1 = a.link1_mass_kg * l1 * l1 / 3.0 + m_elbow * l1 * l1
        m2 = a.link2_mass_kg + a.end_effector_mass_kg
        lc2 = (a.link2_mass_kg * l2 / 2.0 + a.end_effector_mass_kg * l2) / m2
        i2c = (
            a.link2_mass_kg * l2 * l2 / 12.0
            + a.link2_mass_kg * (l2 / 2.0 - lc2) ** 2
            + a.end_effector_mass_kg * (l2 - lc2) ** 2
        )
        return i1, i2c, m2, lc2

    def coriolis(self, t2: float, w1: float, w2: float) -> tuple[float, float]:
        """Coriolis and centrifugal torques at elbow angle ``t2``, joint speeds w1, w2."""
        _, _, m2, lc2 = self._constants
        h = m2 * self.arm.link1_length_m * lc2 * math.sin(t2)
        return -h * (2.0 * w1 * w2 + w2 * w2), h * w1 * w1


def rind_force(
    depth_m: float, strength_n: float, break_depth_m: float, broken: bool, pith_fraction: float
) -> float:
    """Needle force at ``depth_m`` into the stalk: linear rise to ``strength_n`` over
    ``break_depth_m`` while the rind holds, then the pith's lower resistance (plus friction
    growing with depth)."""
    if depth_m <= 0.0:
        return 0.0
    if not broken:
        return strength_n * depth_m / break_depth_m
    return strength_n * pith_fraction * (1.0 + 5.0 * depth_m)


def manual_readings(
    strength_n: float, n: int, rng: np.random.Generator, cv: float = 0.135
) -> np.ndarray:
    """Simulated hand-penetrometer readings of a stalk: the rind strength with the operator's
    scatter (Appendix E: SD 2.32 lbf about a 17.15 lbf mean, about 13.5 %)."""
    return strength_n * (1.0 + cv * rng.standard_normal(n))
