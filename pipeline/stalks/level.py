"""Levelling for pipeline B: the ground at z = 0 with +z up, with fallbacks when it is hidden.

:func:`level_transform` wraps the front end's ground RANSAC
(:func:`pipeline.frontend.level.level_ground`) with the cloud's rough vertical as a check, and two
fallbacks for clouds whose ground is not found (dead leaves in the way, or no ground at all, as in a
scan of a single plant).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.arrays import column_min, group_heads
from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.level import fit_plane_ransac, level_ground, rotation_between
from pipeline.stalks.params import GroundParams


def level_transform(
    cloud: PointCloud, params: GroundParams | None = None, *, up: ArrayLike | None = None
) -> NDArray[np.float64]:
    """T_level_input: the 4x4 transform putting the ground at z = 0 with +z up.

    The ground is the RANSAC plane of :func:`pipeline.frontend.level.level_ground` (brown points;
    its up hint is ``up`` if given, else the camera's -y). With ``up`` given, a plane more than
    ``max_tilt_rad`` from it is not the ground (dead leaves, a wall of leaves), and then, or when no
    ground is found, the fallbacks are: (1) a RANSAC plane through the lowest point along ``up`` of
    every ``cell_m`` cell (the ground is what lies lowest wherever it shows), if it is within
    ``max_tilt_rad`` of ``up``; (2) ``up`` itself as the vertical with the ``fallback_percentile``
    height at z = 0 (a cloud of plants only). Without ``up`` a failed ground is an error asking for
    it.
    """
    p = params or GroundParams()
    u = None
    if up is not None:
        u = np.asarray(up, dtype=np.float64).reshape(3)
        if not np.linalg.norm(u) > 0:
            raise StalkbotError("the up vector must not be zero")
        u = u / np.linalg.norm(u)
    level = p.level if u is None else p.level.model_copy(update={"up_hint": tuple(u)})
    try:
        t = level_ground(cloud, level).transform_array()
        if u is None or _angle(t[2, :3], u) <= p.max_tilt_rad:
            return t
    except StalkbotError as exc:
        if u is None:
            raise StalkbotError(
                f"{exc}; give the cloud's vertical (--up x,y,z) to use the lowest points as "
                "the ground instead"
            ) from exc
    assert u is not None
    t = np.eye(4)
    t[:3, :3] = rotation_between(u, [0.0, 0.0, 1.0])
    lows = _lowest_per_cell(cloud.xyz @ t[:3, :3].T, p.cell_m)
    plane = _lowest_plane(lows, p)
    if plane is not None:
        t[:3, :3] = rotation_between(plane[:3], [0.0, 0.0, 1.0]) @ t[:3, :3]
        t[2, 3] = plane[3]
        return t
    z = cloud.xyz @ t[2, :3]
    t[2, 3] = -float(np.percentile(z, p.fallback_percentile)) if len(z) else 0.0
    return t


def _angle(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


def _lowest_per_cell(xyz: NDArray[np.float64], cell_m: float) -> NDArray[np.float64]:
    """The lowest point (by z) of every ``cell_m`` x-y cell."""
    if not len(xyz):
        return xyz
    ij = np.floor((xyz[:, :2] - column_min(xyz[:, :2])) / cell_m).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    return xyz[group_heads(key, np.lexsort((xyz[:, 2], key)))]


def _lowest_plane(lows: NDArray[np.float64], p: GroundParams) -> NDArray[np.float64] | None:
    """Plane (unit normal up, offset) of the ground through the cells' lowest points, or None
    if there is no plane holding ``level.min_inlier_fraction`` of them near the vertical."""
    if len(lows) < 3:
        return None
    level = p.level.model_copy(update={"up_hint": (0.0, 0.0, 1.0)})
    try:
        plane, inl = fit_plane_ransac(lows, level, np.random.default_rng(p.level.seed))
    except StalkbotError:
        return None
    if plane[2] < 0:
        plane = -plane
    if inl.mean() < p.level.min_inlier_fraction or _angle(plane[:3], np.array([0, 0, 1.0])) > (
        p.max_tilt_rad
    ):
        return None
    return plane
