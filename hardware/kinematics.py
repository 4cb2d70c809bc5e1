"""Closed-form kinematics of the PRR arm (thesis section 4.2), vectorised over many targets.

Robot frame: origin at the foot of the linear stage at ground level, x forward along the row,
y to the robot's left, z up (metres). Joints ``q = (z, theta1, theta2)``: the stage height, the
first rotary joint about +z from +x, and the second relative to the first (0 = straight).

Two elbow solutions exist for a planar RR arm. The side rule of section 4.2: the elbow is on the
left of the shoulder-to-target line (theta2 < 0) for stalks left of the robot (y >= 0) and on
the right (theta2 > 0) for stalks to the right; with home trailing behind the stage this keeps
the elbow behind the stalk on both sides. Targets closer than ``extension_margin_m`` to full
extension are refused so the arm never sits at the singularity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from hardware.config import ArmParams, StageParams
from pipeline.errors import StalkbotError

Elbow = Literal["auto", "left", "right"]

OK, NOT_FINITE, TOO_FAR, TOO_CLOSE, STAGE_RANGE, JOINT_LIMIT = range(6)
REASONS: dict[int, str] = {
    OK: "reachable",
    NOT_FINITE: "target is not a finite number (NaN or inf)",
    TOO_FAR: "beyond the arm's reach (inside the margin from full extension)",
    TOO_CLOSE: "closer to the stage than the elbow limit allows",
    STAGE_RANGE: "height outside the linear stage's stroke",
    JOINT_LIMIT: "needs a joint angle outside its limits",
}
TWO_PI = 2.0 * np.pi


class Unreachable(StalkbotError):
    """A target the arm cannot reach; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, target: np.ndarray, code: int, arm: ArmParams, stage: StageParams) -> None:
        self.code = code
        self.reason = REASONS[code]
        x, y, z = (float(v) for v in target)
        hint = (
            f"reach {arm.min_reach_m:.3f}-{arm.max_reach_m:.3f} m from the stage axis, "
            f"height {stage.min_z_m:.2f}-{stage.max_z_m:.2f} m"
        )
        super().__init__(
            f"target ({x:.3f}, {y:.3f}, {z:.3f}) m (robot frame) is unreachable: {self.reason}; "
            f"the workspace is {hint}"
        )


@dataclass(frozen=True)
class IKBatch:
    """Inverse kinematics of N targets: ``q`` (N, 3) = (z, theta1, theta2), NaN where a target
    is unreachable; ``code`` (N,) the reason (0 = reachable)."""

    q: np.ndarray
    code: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.code == OK


def forward(arm: ArmParams, stage: StageParams, q: np.ndarray) -> np.ndarray:
    """Tool positions (..., 3) for joint vectors ``q`` (..., 3)."""
    q = np.asarray(q, dtype=np.float64)
    z, t1, t2 = q[..., 0], q[..., 1], q[..., 2]
    l1, l2 = arm.link1_length_m, arm.link2_length_m
    x = l1 * np.cos(t1) + l2 * np.cos(t1 + t2)
    y = l1 * np.sin(t1) + l2 * np.sin(t1 + t2)
    return np.stack([x, y, z + stage.tool_offset_m], axis=-1)


def elbow_position(arm: ArmParams, q: np.ndarray) -> np.ndarray:
    """The elbow's (x, y) in the arm plane (..., 2)."""
    t1 = np.asarray(q, dtype=np.float64)[..., 1]
    return np.stack([np.cos(t1), np.sin(t1)], axis=-1) * arm.link1_length_m


def planar_ik(
    x: np.ndarray, y: np.ndarray, l1: float, l2: float, sign: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form RR IK for links ``l1``, ``l2``; ``sign`` -1 for elbow left, +1 for right.

    Returns (theta1 in [0, 2 pi), theta2, r): the law-of-cosines solution of section 4.2,
    theta2 = sign (pi - alpha), theta1 = phi - sign beta. NaN where out of reach.
    """
    r2 = x * x + y * y
    r = np.sqrt(r2)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_alpha = (l1 * l1 + l2 * l2 - r2) / (2.0 * l1 * l2)
        cos_beta = (l1 * l1 + r2 - l2 * l2) / (2.0 * l1 * r)
        alpha = np.arccos(cos_alpha)
        beta = np.arccos(np.clip(cos_beta, -1.0, 1.0))
    beta = np.where(np.abs(cos_alpha) <= 1.0, beta, np.nan)
    t2 = sign * (np.pi - alpha)
    t1 = np.mod(np.arctan2(y, x) - sign * beta, TWO_PI)
    return t1, t2, r


def elbow_sign(y: np.ndarray, elbow: Elbow = "auto") -> np.ndarray:
    """-1 (elbow left) for targets with y >= 0 under the side rule, +1 (right) otherwise."""
    y = np.asarray(y, dtype=np.float64)
    if elbow == "left":
        return np.full_like(y, -1.0)
    if elbow == "right":
        return np.ones_like(y)
    return np.where(y >= 0.0, -1.0, 1.0)


def _wrap_into(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Shift angles by multiples of 2 pi into [lo, hi] where possible."""
    shifted = lo + np.mod(t - lo, TWO_PI)
    return np.where(shifted <= hi, shifted, t)


def inverse(
    arm: ArmParams, stage: StageParams, targets: np.ndarray, elbow: Elbow = "auto"
) -> IKBatch:
    """Joint vectors for tool targets (N, 3) in the robot frame, with a reason per target."""
    p = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    if p.shape[-1] != 3:
        raise StalkbotError(f"targets must be (N, 3) x, y, z in metres, got shape {p.shape}")
    x, y, zt = p[:, 0], p[:, 1], p[:, 2]
    sign = elbow_sign(y, elbow)
    t1, t2, r = planar_ik(x, y, arm.link1_length_m, arm.link2_length_m, sign)
    t1 = _wrap_into(t1, arm.theta1_min_rad, arm.theta1_max_rad)
    z = zt - stage.tool_offset_m
    code = np.full(p.shape[0], OK, dtype=np.int8)
    # Later assignments win, so order from least to most fundamental.
    bad_joint = (t1 < arm.theta1_min_rad) | (t1 > arm.theta1_max_rad)
    bad_joint |= (t2 < arm.theta2_min_rad) | (t2 > arm.theta2_max_rad)
    code[bad_joint] = JOINT_LIMIT
    code[(z < stage.min_z_m) | (z > stage.max_z_m)] = STAGE_RANGE
    code[r < arm.min_reach_m] = TOO_CLOSE
    code[r > arm.max_reach_m] = TOO_FAR
    code[~np.isfinite(p).all(axis=1)] = NOT_FINITE
    q = np.stack([z, t1, t2], axis=1)
    q[code != OK] = np.nan
    return IKBatch(q=q, code=code)


def solve(
    arm: ArmParams, stage: StageParams, target: np.ndarray, elbow: Elbow = "auto"
) -> np.ndarray:
    """Joint vector (3,) for one target; raises :class:`Unreachable` with the reason."""
    t = np.asarray(target, dtype=np.float64).reshape(3)
    batch = inverse(arm, stage, t[None, :], elbow)
    if batch.code[0] != OK:
        raise Unreachable(t, int(batch.code[0]), arm, stage)
    return batch.q[0]


def jacobian_planar(arm: ArmParams, q: np.ndarray) -> np.ndarray:
    """d(x, y)/d(theta1, theta2) as (..., 2, 2)."""
    q = np.asarray(q, dtype=np.float64)
    t1, t12 = q[..., 1], q[..., 1] + q[..., 2]
    l1, l2 = arm.link1_length_m, arm.link2_length_m
    j = np.empty((*q.shape[:-1], 2, 2))
    j[..., 0, 0] = -l1 * np.sin(t1) - l2 * np.sin(t12)
    j[..., 0, 1] = -l2 * np.sin(t12)
    j[..., 1, 0] = l1 * np.cos(t1) + l2 * np.cos(t12)
    j[..., 1, 1] = l2 * np.cos(t12)
    return j
