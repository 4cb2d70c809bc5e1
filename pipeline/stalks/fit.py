"""Confirm and size a stalk line of pipeline B with a cylinder fit to the cloud around it.

The slice centroids of :mod:`pipeline.stalks.detect` give a stalk's axis to about a centimetre but
say nothing of its shape: a vertical leaf near the ground passes the line test as well
(thesis Figure 6.7). Here the cloud points near the line are fitted with a cylinder by the
geometric least squares of pipeline A (:func:`pipeline.cylinder.fit.refine`); the line is a
stalk when enough of those points lie on the fitted surface with their normals radial
(a stalk's normals point away from its axis; a flat leaf's all point one way) and the radius is
plausible. The fitted radius is the stalk's reported radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.arrays import column_max, column_min
from pipeline.cloud import PointCloud
from pipeline.cylinder.fit import Cylinder, refine
from pipeline.stalks.params import CylinderCheckParams


@dataclass(frozen=True)
class StalkFit:
    """A confirmed stalk's cylinder (metres) and how many points support it."""

    cylinder: Cylinder
    inliers: int
    near: int

    @property
    def radius_m(self) -> float:
        return self.cylinder.radius


class CloudIndex:
    """A cloud's points sorted along one horizontal axis, built once and shared by every
    stalk's fit.

    With ``segments`` (L, 2, 3: base and top of each), only the points within ``radius_m``
    horizontally of one of their x-y paths are indexed: all that :meth:`near_segment` can
    return for those segments within that radius. The sort is along the longer horizontal
    extent (the row), so a near-vertical stalk's slab of it holds few points: a binary search
    and one distance test over them, where a k-d tree took a ball query every radius along the
    segment and the union of their answers, more than twice the time a fit.
    """

    def __init__(
        self,
        cloud: PointCloud,
        segments: NDArray[np.float64] | None = None,
        radius_m: float = 0.0,
    ) -> None:
        if segments is not None and len(cloud):
            cloud = cloud.select(near_paths(cloud.xyz[:, :2], segments[..., :2], radius_m))
        self.cloud = cloud
        xy = cloud.xyz[:, :2]
        span = column_max(xy) - column_min(xy) if len(cloud) else np.zeros(2)
        self._axis = int(np.argmax(span))
        self._order = np.argsort(cloud.xyz[:, self._axis], kind="stable")
        self._sorted = cloud.xyz[self._order]

    def near_segment(
        self, base: NDArray[np.float64], top: NDArray[np.float64], radius_m: float
    ) -> NDArray[np.intp]:
        """Indices (ascending) of the points within ``radius_m`` of the segment base-top."""
        a, b = self._axis, 1 - self._axis
        lo, hi = min(base[a], top[a]) - radius_m, max(base[a], top[a]) + radius_m
        i0 = int(np.searchsorted(self._sorted[:, a], lo, "left"))
        i1 = int(np.searchsorted(self._sorted[:, a], hi, "right"))
        slab = self._sorted[i0:i1]
        across = slab[:, b]
        box = (across >= min(base[b], top[b]) - radius_m) & (
            across <= max(base[b], top[b]) + radius_m
        )
        d = top - base
        q = slab[box] - base
        s = np.clip(q @ d / max(float(np.linalg.norm(d)) ** 2, 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(q - s[:, None] * d, axis=1)
        return np.sort(self._order[i0:i1][box][dist <= radius_m])


def near_paths(
    xy: NDArray[np.float64], paths: NDArray[np.float64], radius_m: float
) -> NDArray[np.bool_]:
    """Which ``xy`` points lie in a ``radius_m`` grid cell within one cell of a cell that one
    of the 2-D ``paths`` (L, 2, 2: start and end) crosses; a superset of those within
    ``radius_m`` of a path."""
    if not len(paths) or not len(xy) or radius_m <= 0:
        return np.zeros(len(xy), dtype=bool)
    origin = column_min(xy)
    ij = np.floor((xy - origin) / radius_m).astype(np.int64)
    shape = column_max(ij) + 3
    grid = np.zeros(shape, dtype=bool)
    length = np.linalg.norm(paths[:, 1] - paths[:, 0], axis=1).max()
    t = np.linspace(0.0, 1.0, max(2, int(np.ceil(2 * length / radius_m)) + 1))
    along = paths[:, None, 0] + t[None, :, None] * (paths[:, None, 1] - paths[:, None, 0])
    cells = np.floor((along.reshape(-1, 2) - origin) / radius_m).astype(np.int64) + 1
    for d in np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]):
        c = cells + d
        c = c[(c >= 0).all(axis=1) & (c < shape).all(axis=1)]
        grid[c[:, 0], c[:, 1]] = True
    return grid[ij[:, 0] + 1, ij[:, 1] + 1]


def fit_stalk_cylinder(
    index: CloudIndex,
    base: NDArray[np.float64],
    top: NDArray[np.float64],
    params: CylinderCheckParams | None = None,
    *,
    strong: bool = False,
) -> StalkFit | None:
    """The cylinder of the stalk along base-top, or None when the points are not a stalk.

    ``strong`` asks more of it (the ``short_*`` limits, for a stalk seen over a short stretch,
    whose few slice centroids say little): more of its points on the surface, a stalk's
    radius (a leaf's edge fits a thin one), its axis near vertical."""
    p = params or CylinderCheckParams()
    near = index.near_segment(base, top, p.search_m)
    if len(near) < p.min_inliers:
        return None
    pts = index.cloud.xyz[near]
    nrm = None if index.cloud.normals is None else index.cloud.normals[near]
    axis = (top - base) / np.linalg.norm(top - base)
    q = pts - base
    dist = np.linalg.norm(q - (q @ axis)[:, None] * axis, axis=1)
    start = Cylinder(
        base.copy(), axis, float(np.clip(np.median(dist), p.min_radius_m, p.max_radius_m))
    )
    rng = np.random.default_rng(p.seed)
    cyl = start
    # Two rounds: fit to every near point, then to the inliers of the first fit only (leaves
    # and neighbours near the stalk pull the first fit; they fall out of its inlier band).
    for _ in range(2):
        mask = surface_inliers(pts, None, cyl, max(p.surface_tol_m, 0.5 * cyl.radius), 0.0)
        if mask.sum() < 6:
            return None
        cyl = refine(pts[mask], cyl, max_points=p.max_points, rng=rng)
    if not p.min_radius_m <= cyl.radius <= p.max_radius_m:
        return None
    if np.arccos(min(1.0, abs(float(cyl.axis @ axis)))) > p.max_tilt_rad:
        return None
    mid = 0.5 * (base + top)
    off = mid - cyl.center
    if np.linalg.norm(off - (off @ cyl.axis) * cyl.axis) > p.max_shift_m:
        return None
    inl = surface_inliers(pts, nrm, cyl, p.surface_tol_m, p.cos_normal)
    count = int(inl.sum())
    if count < p.min_inliers or count < p.min_inlier_fraction * len(near):
        return None
    if strong:
        if count < p.short_min_inliers or count < p.short_min_inlier_fraction * len(near):
            return None
        if cyl.radius < p.short_min_radius_m:
            return None
        if np.arccos(min(1.0, abs(float(cyl.axis[2])))) > p.short_max_lean_rad:
            return None
    if nrm is not None and normal_alignment(nrm[inl], cyl.axis) > p.max_normal_alignment:
        return None
    return StalkFit(cyl, count, len(near))


def surface_inliers(
    points: NDArray[np.float64],
    normals: NDArray[np.float64] | None,
    cyl: Cylinder,
    tol_m: float,
    cos_normal: float,
) -> NDArray[np.bool_]:
    """Points within ``tol_m`` of the cylinder's surface (and, with ``normals`` and
    ``cos_normal`` > 0, whose normal is within acos(cos_normal) of the radial direction)."""
    q = points - cyl.center
    radial = q - (q @ cyl.axis)[:, None] * cyl.axis
    dist = np.linalg.norm(radial, axis=1)
    ok = np.abs(dist - cyl.radius) <= tol_m
    if normals is not None and cos_normal > 0.0:
        ok &= np.abs((normals * radial).sum(axis=1)) >= cos_normal * dist
    return ok


def normal_alignment(normals: NDArray[np.float64], axis: NDArray[np.float64]) -> float:
    """How much ``normals`` agree in direction across ``axis``, sign ignored: 0 to 1.

    The mean resultant length of their doubled angles around the axis: a flat leaf's normals
    all point one way (about 1); a stalk's turn with its surface (half a circle seen: 0, a
    quarter: 0.64).
    """
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = 2.0 * np.arctan2(normals @ e2, normals @ e1)
    if not len(ang):
        return 1.0
    return float(np.hypot(np.cos(ang).mean(), np.sin(ang).mean()))
