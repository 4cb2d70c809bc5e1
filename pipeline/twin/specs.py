"""Plain data of a twin field: stalks, leaves, vines, the ground (world frame, metres).

:mod:`pipeline.twin.field` draws these from a seed and meshes them; tests build them by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class StalkSpec:
    """One stalk: a straight axis from ``base`` along unit ``axis`` for ``height_m``."""

    id: int
    plant: int
    row: int
    base: F64
    axis: F64
    height_m: float
    radius_base_m: float
    taper: float
    nodes_m: F64  # distances of the nodes along the axis from the base
    rind_strength_n: float
    tint: F64

    def radius_at(self, s_m: float | F64) -> F64:
        """Radius (m) at distance ``s_m`` along the axis, nodes excluded."""
        s = np.clip(np.asarray(s_m, dtype=np.float64), 0.0, self.height_m)
        return self.radius_base_m * (1.0 - (1.0 - self.taper) * s / self.height_m)

    @property
    def top(self) -> F64:
        return self.base + self.height_m * self.axis


@dataclass(frozen=True)
class LeafSpec:
    """A blade as a centre line with across-vectors, widths and the V-fold of the midrib."""

    label: int
    centers: F64
    sides: F64
    widths: F64
    fold_m: F64
    tint: F64


@dataclass(frozen=True)
class VineSpec:
    centers: F64
    radius_m: float
    tint: F64


@dataclass(frozen=True)
class Ground:
    """z(x, y) = tilt + ridges along the rows + a sum of smooth bumps."""

    tilt_x: float = 0.0
    tilt_y: float = 0.0
    origin: tuple[float, float] = (0.0, 0.0)
    rows_y: tuple[float, ...] = ()
    ridge_height_m: float = 0.0
    ridge_width_m: float = 0.15
    bumps: F64 = field(default_factory=lambda: np.zeros((0, 4)))  # (amp, kx, ky, phase)

    def height(self, x: F64 | float, y: F64 | float) -> F64:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = self.tilt_x * (x - self.origin[0]) + self.tilt_y * (y - self.origin[1])
        for ry in self.rows_y:
            z = z + self.ridge_height_m * np.exp(-0.5 * ((y - ry) / self.ridge_width_m) ** 2)
        for amp, kx, ky, ph in self.bumps:
            z = z + amp * np.sin(kx * x + ky * y + ph)
        return z


@dataclass(frozen=True)
class SheathSpec:
    """A leaf sheath: a short tube wrapping stalk ``stalk`` above a node. It is labelled as that
    stalk (its points lie on the stalk's cylinder, and a grip or needle there meets the stalk)
    but coloured like a leaf."""

    stalk: int
    centers: F64
    radii: F64
    tint: F64


@dataclass(frozen=True)
class CameraView:
    """Where the cameras see the field from: their optical centres ``height_m`` above the
    ground on the line y = 0 (they look towards +y), the slopes (tangents) of their lowest and
    highest rays and the tangent of half their horizontal field of view."""

    height_m: float
    tan_low: float
    tan_high: float
    tan_half_width: float

    @classmethod
    def spanning(cls, distance_m: float, top_m: float) -> CameraView:
        """A view that sees from the ground up to ``top_m`` at ``distance_m``."""
        d = max(distance_m, 0.05)
        return cls(0.5 * top_m, -0.5 * top_m / d, 0.5 * top_m / d, 1.0)

    def heights(self, distance_m: float | F64) -> tuple[F64, F64]:
        """Lowest and highest heights above the cameras' ground seen at ``distance_m``."""
        d = np.asarray(distance_m, dtype=np.float64)
        return self.height_m + d * self.tan_low, self.height_m + d * self.tan_high


@dataclass(frozen=True)
class ClumpSpec:
    """A tight clump: its stalks' ids, each set beside the one before it, and the height
    (world z) at which their surface gaps were drawn (they are near-parallel, so the gaps
    change only a little with height)."""

    stalks: tuple[int, ...]
    z_m: float


@dataclass(frozen=True)
class FieldGeometry:
    """All objects of a field; the truth is ``stalks``. ``clumps`` and ``hidden_m`` record
    two of the hard cases (:mod:`pipeline.twin.hard_cases`): the tight clumps, and the stalks
    leaves hide from the cameras but for a window (:mod:`pipeline.twin.hidden_stalks`; stalk
    id: the window's lowest and highest world z)."""

    stalks: list[StalkSpec]
    leaves: list[LeafSpec]
    vines: list[VineSpec]
    ground: Ground
    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]
    sheaths: list[SheathSpec] = field(default_factory=list)
    clumps: list[ClumpSpec] = field(default_factory=list)
    hidden_m: dict[int, tuple[float, float]] = field(default_factory=dict)
