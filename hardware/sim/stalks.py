"""Stalk geometry the simulation grips and punctures, independent of the twin package.

A stalk is a straight axis from ``base`` to ``top`` (metres, robot frame), a radius and a rind
strength (N, what the penetrometer's peak force measures). :func:`from_truth` adapts the twin's
truth stalks (objects with ``base``, ``top``, ``radius`` and ``rind_strength_n``) given the
pose of the world in the robot frame.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from pipeline.errors import StalkbotError

DEFAULT_DIAMETER_M = 0.022
DEFAULT_RIND_STRENGTH_N = 76.3
"""The thesis's mean reading, 17.15 lbf (Appendix E), in newtons."""


@dataclass(frozen=True)
class StalkGeometry:
    base: tuple[float, float, float]
    top: tuple[float, float, float]
    radius_m: float
    rind_strength_n: float

    def __post_init__(self) -> None:
        vals = [*self.base, *self.top, self.radius_m, self.rind_strength_n]
        if not np.isfinite(vals).all() or self.radius_m <= 0 or self.rind_strength_n <= 0:
            raise StalkbotError(
                f"stalk needs finite coordinates, radius > 0 and rind strength > 0; got {self}"
            )
        if self.top[2] <= self.base[2]:
            raise StalkbotError("stalk top must be above its base")

    def axis_xy_at(self, z: float) -> np.ndarray | None:
        """The axis's (x, y) at height ``z``, or None if ``z`` is outside the stalk."""
        b, t = np.asarray(self.base), np.asarray(self.top)
        if not b[2] <= z <= t[2]:
            return None
        f = (z - b[2]) / (t[2] - b[2])
        return (b + f * (t - b))[:2]


@dataclass(frozen=True)
class LeafGeometry:
    """A leaf blade as a polyline of points (m, robot frame): thin (``thickness_m``) and weak
    (``strength_n``, what the needle needs to pierce it), so gripping one is not a reading."""

    points: tuple[tuple[float, float, float], ...]
    thickness_m: float = 0.0015
    strength_n: float = 4.0

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
            raise StalkbotError("a leaf needs at least two finite (x, y, z) points")

    def distance_m(self, p: np.ndarray) -> float:
        """Shortest distance from point ``p`` to the blade's centre line."""
        pts = np.asarray(self.points, dtype=np.float64)
        a, b = pts[:-1], pts[1:]
        ab = b - a
        f = np.clip(np.einsum("ij,ij->i", np.asarray(p) - a, ab) / np.einsum("ij,ij->i", ab, ab),
                    0.0, 1.0)  # fmt: skip
        return float(np.min(np.linalg.norm(a + f[:, None] * ab - p, axis=1)))


def upright_stalk(
    at: np.ndarray,
    diameter_m: float = DEFAULT_DIAMETER_M,
    rind_strength_n: float = DEFAULT_RIND_STRENGTH_N,
    height_m: float = 2.0,
) -> StalkGeometry:
    """A vertical stalk standing on the ground through point ``at``."""
    x, y = float(at[0]), float(at[1])
    return StalkGeometry((x, y, 0.0), (x, y, height_m), diameter_m / 2.0, rind_strength_n)


def from_truth(
    stalks: Iterable[object],
    T_robot_world: np.ndarray | None = None,
    default_strength_n: float = DEFAULT_RIND_STRENGTH_N,
) -> list[StalkGeometry]:
    """Twin truth stalks (``base``, ``top``, ``radius``, optional ``rind_strength_n``) mapped
    into the robot frame by the 4x4 ``T_robot_world`` (identity if None)."""
    T = np.eye(4) if T_robot_world is None else np.asarray(T_robot_world, dtype=np.float64)
    out = []
    for s in stalks:
        ends = np.array([getattr(s, "base"), getattr(s, "top")], dtype=np.float64)  # noqa: B009
        ends = ends @ T[:3, :3].T + T[:3, 3]
        radius = getattr(s, "radius", None)
        strength = getattr(s, "rind_strength_n", None)
        if radius is None:
            continue
        lo, hi = (ends[0], ends[1]) if ends[0, 2] <= ends[1, 2] else (ends[1], ends[0])
        out.append(
            StalkGeometry(
                (float(lo[0]), float(lo[1]), float(lo[2])),
                (float(hi[0]), float(hi[1]), float(hi[2])),
                float(radius),
                float(strength) if strength is not None else default_strength_n,
            )
        )
    return out
