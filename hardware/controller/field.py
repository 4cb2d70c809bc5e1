"""The twin field the simulated robot stands in, as the controller keeps it (world frame, m).

The server reads a twin dataset's truth (and regrows its leaves and ground) and sends the
controller the geometry alone (:class:`hardware.controller.protocol.SetField`), so the
controller needs nothing of the twin package. :meth:`FieldGeometry.near` gives the stalks and
leaves within reach of a robot pose, in the robot frame, for the simulation to grip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hardware.controller.protocol import SetField
from hardware.sim.stalks import LeafGeometry, StalkGeometry
from pipeline.errors import StalkbotError

F64 = NDArray[np.float64]

FIELD_MARGIN_M = 1.5
"""Stalks and leaves further than this along the row from the robot are left out of the
simulation: the arm reaches about 0.6 m."""


def planar_pose(x_m: float, y_m: float = 0.0, yaw_rad: float = 0.0, z_m: float = 0.0) -> F64:
    """T_world_robot of a robot at (x, y) heading ``yaw`` with its frame at height ``z``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0, x_m], [s, c, 0, y_m], [0, 0, 1, z_m], [0, 0, 0, 1.0]])


@dataclass(frozen=True)
class FieldGeometry:
    """A field's stalks (ends (S, 2, 3), radii and rind strengths), leaf centre lines, the
    ground's height along the row and the row's extent, all in the world frame."""

    dataset_id: int
    profile: str
    stalk_ends: F64
    stalk_radius_m: F64
    stalk_strength_n: F64
    leaves: tuple[F64, ...]
    ground_x_m: F64
    ground_z_m: F64
    x_range_m: tuple[float, float]

    @classmethod
    def from_command(cls, cmd: SetField) -> FieldGeometry:
        """The field of a ``field`` command; raises :class:`StalkbotError` naming what is
        malformed."""
        try:
            stalks = cmd.stalks.array().astype(np.float64).reshape(-1, 8)
            points = cmd.leaf_points.array().astype(np.float64).reshape(-1, 3)
            sizes = cmd.leaf_sizes.array().astype(np.int64).reshape(-1)
            ground = cmd.ground.array().astype(np.float64).reshape(-1, 2)
        except ValueError as exc:
            raise StalkbotError(f"the field's arrays are malformed: {exc}") from exc
        if not (np.isfinite(stalks).all() and np.isfinite(points).all()):
            raise StalkbotError("the field's stalks and leaves must be finite numbers")
        if (sizes < 0).any() or int(sizes.sum()) != len(points):
            raise StalkbotError("the leaves' sizes do not add up to their points")
        if np.any(stalks[:, 6:] <= 0):
            raise StalkbotError("every stalk needs a radius and a rind strength above 0")
        gx, gz = ground[:, 0], ground[:, 1]
        if len(gx) == 0 or np.any(np.diff(gx) <= 0) or not np.isfinite(ground).all():
            raise StalkbotError("the ground profile needs finite heights at rising x")
        lo, hi = cmd.x_range_m
        if not lo <= hi:
            raise StalkbotError(f"the row's extent {lo:.2f}-{hi:.2f} m is empty")
        cuts = np.cumsum(sizes)[:-1]
        leaves = tuple(c for c in np.split(points, cuts) if len(c) >= 2) if len(sizes) else ()
        return cls(
            dataset_id=cmd.dataset_id,
            profile=cmd.profile,
            stalk_ends=stalks[:, :6].reshape(-1, 2, 3),
            stalk_radius_m=stalks[:, 6].copy(),
            stalk_strength_n=stalks[:, 7].copy(),
            leaves=leaves,
            ground_x_m=gx.copy(),
            ground_z_m=gz.copy(),
            x_range_m=(float(lo), float(hi)),
        )

    def ground_z(self, x_m: float) -> float:
        """The ground's height (m) at ``x_m`` along the row."""
        return float(np.interp(x_m, self.ground_x_m, self.ground_z_m))

    def contains(self, x_m: float) -> bool:
        lo, hi = self.x_range_m
        return lo <= x_m <= hi

    def near(self, pose: F64) -> tuple[list[StalkGeometry], list[LeafGeometry]]:
        """The stalks and leaves within :data:`FIELD_MARGIN_M` along the row of the robot at
        ``pose`` (T_world_robot), in the robot frame."""
        x = float(pose[0, 3])
        inv = np.linalg.inv(pose)
        rot, shift = inv[:3, :3].T, inv[:3, 3]
        stalks = []
        mid_x = self.stalk_ends[:, :, 0].mean(axis=1)
        for i in np.flatnonzero(np.abs(mid_x - x) < FIELD_MARGIN_M):
            ends = self.stalk_ends[i] @ rot + shift
            lo, hi = (ends[0], ends[1]) if ends[0, 2] <= ends[1, 2] else (ends[1], ends[0])
            stalks.append(
                StalkGeometry(
                    (float(lo[0]), float(lo[1]), float(lo[2])),
                    (float(hi[0]), float(hi[1]), float(hi[2])),
                    float(self.stalk_radius_m[i]),
                    float(self.stalk_strength_n[i]),
                )
            )
        leaves = [
            LeafGeometry(tuple(map(tuple, (c @ rot + shift).tolist())))
            for c in self.leaves
            if abs(float(c[:, 0].mean()) - x) < FIELD_MARGIN_M
        ]
        return stalks, leaves
