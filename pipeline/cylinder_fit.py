"""Cylinder geometry for pipeline A: pair sampling, batched two-point hypotheses, scoring, refit.

Everything here works on whole batches of hypotheses at once (numpy arrays with one row per
hypothesis), so the RANSAC loop in :mod:`pipeline.cylinder` never runs Python code per
hypothesis. Points are expected centred near the origin (the caller subtracts a centroid) so
that the expanded squared-distance formulas below lose no precision.

A cylinder is an axis line (a point ``center`` on it and a unit direction ``axis``) and a
``radius``, all in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Cylinder:
    """One cylinder: a point on its axis, the unit axis direction, the radius (metres)."""

    center: F64
    axis: F64
    radius: float


@dataclass(frozen=True)
class Hypotheses:
    """A batch of cylinder hypotheses, one row each (H x 3, H x 3, H)."""

    center: F64
    axis: F64
    radius: F64

    def __len__(self) -> int:
        return int(self.radius.shape[0])

    def take(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> Hypotheses:
        return Hypotheses(self.center[index], self.axis[index], self.radius[index])

    def cylinder(self, i: int) -> Cylinder:
        return Cylinder(self.center[i].copy(), self.axis[i].copy(), float(self.radius[i]))


def _rows_dot(a: F64, b: F64) -> F64:
    return np.einsum("ij,ij->i", a, b)


class PairSampler:
    """Draws the second point of a pair from the first's voxel cell, in O(1) per draw.

    The cloud is binned into cubes of ``cell_m`` on a few grids shifted by fractions of a
    cell (so a stalk cut by a cell boundary in one grid is whole in another); a draw picks a
    grid at random and a random point of the first point's cell in it. Building costs a few
    sorts of the cloud once; a KD-tree query per draw costs far more than the scoring saves.
    """

    SHIFTS = (0.0, 0.5, 0.25, 0.75)

    def __init__(self, xyz: F64, cell_m: float) -> None:
        self._order: list[NDArray[np.intp]] = []
        self._start: list[NDArray[np.intp]] = []
        self._count: list[NDArray[np.intp]] = []
        lo = xyz.min(axis=0)
        for shift in self.SHIFTS:
            cells = np.floor((xyz - lo) / cell_m + shift).astype(np.int64)
            dims = cells.max(axis=0) + 1
            keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
            order = np.argsort(keys, kind="stable")
            _, first, inverse, counts = np.unique(
                keys[order], return_index=True, return_inverse=True, return_counts=True
            )
            start = np.empty(len(xyz), dtype=np.intp)
            count = np.empty(len(xyz), dtype=np.intp)
            start[order] = first[inverse]
            count[order] = counts[inverse]
            self._order.append(order)
            self._start.append(start)
            self._count.append(count)

    def draw(self, i1: NDArray[np.intp], rng: np.random.Generator) -> NDArray[np.intp]:
        """A random cell-mate for each index in ``i1`` (itself, if alone in its cell)."""
        grid = rng.integers(len(self.SHIFTS), size=len(i1))
        i2 = np.empty_like(i1)
        for g in range(len(self.SHIFTS)):
            sel = grid == g
            first = i1[sel]
            pick = (rng.random(len(first)) * self._count[g][first]).astype(np.intp)
            i2[sel] = self._order[g][self._start[g][first] + pick]
        return i2


def two_point_hypotheses(
    p1: F64, n1: F64, p2: F64, n2: F64, up: F64, *, min_normal_sin: float
) -> tuple[Hypotheses, NDArray[np.bool_]]:
    """Cylinders from point pairs and their normals (thesis Algorithm 1, lines 8-11).

    axis = n1 x n2; the axis line passes through the point of the normal line of p1 closest to
    the normal line of p2 (the common perpendicular of the two normal lines is parallel to
    n1 x n2, so that line holds both closest points); radius = distance of p1 to the axis line
    (line 11's ``||axis - p1||`` is a typo, SPEC section 3 A). Pairs whose normals are closer
    than ``asin(min_normal_sin)`` to parallel are marked invalid: their axis is noise.

    Returns the hypotheses (axis oriented so that axis . up >= 0) and a validity mask.
    """
    cross = np.cross(n1, n2)
    norm = np.linalg.norm(cross, axis=1)
    n1n1 = _rows_dot(n1, n1)
    n2n2 = _rows_dot(n2, n2)
    valid = norm >= min_normal_sin * np.sqrt(n1n1 * n2n2)
    axis = cross / np.where(norm > 0, norm, 1.0)[:, None]
    axis *= np.where(axis @ up < 0, -1.0, 1.0)[:, None]
    # Closest point on p1 + s n1 to the line p2 + t n2 (thesis line 9-10, written with the
    # standard closed form, which is the same expression without the extra cross product).
    w0 = p1 - p2
    b = _rows_dot(n1, n2)
    d = _rows_dot(n1, w0)
    e = _rows_dot(n2, w0)
    denom = n1n1 * n2n2 - b * b
    s = (b * e - n2n2 * d) / np.where(denom > 0, denom, 1.0)
    center = p1 + s[:, None] * n1
    q = p1 - center
    radial = q - _rows_dot(q, axis)[:, None] * axis
    radius = np.linalg.norm(radial, axis=1)
    return Hypotheses(center, axis, radius), valid


def distance_to_axis(points: F64, cyl: Cylinder) -> F64:
    """Distance of each point to the cylinder's axis line, metres."""
    q = points - cyl.center
    along = q @ cyl.axis
    return np.sqrt(np.maximum((q * q).sum(axis=1) - along * along, 0.0))


def count_inliers(
    points: F64,
    normals: F64 | None,
    hyp: Hypotheses,
    *,
    tol_m: float,
    cos_normal: float,
) -> NDArray[np.int64]:
    """Inlier counts of every hypothesis on ``points`` (H hypotheses x M points at once).

    A point is an inlier when its distance to the cylinder surface is at most ``tol_m`` and,
    if ``normals`` are given and ``cos_normal > 0``, its normal is within acos(cos_normal) of
    the cylinder's radial direction there (the two thresholds are separate, not a weighted sum
    as in PCL). Squared distances are expanded into matrix products so BLAS does the work:
    |q|^2 - (q.a)^2 with q = p - c.
    """
    if len(hyp) == 0:
        return np.zeros(0, dtype=np.int64)
    pc = points @ hyp.center.T  # (M, H)
    pa = points @ hyp.axis.T
    ca = _rows_dot(hyp.center, hyp.axis)
    pp = (points * points).sum(axis=1)[:, None]
    cc = _rows_dot(hyp.center, hyp.center)[None, :]
    along = pa - ca[None, :]
    d2 = pp - 2.0 * pc + cc - along * along
    lo = np.maximum(hyp.radius - tol_m, 0.0) ** 2
    hi = (hyp.radius + tol_m) ** 2
    ok = (d2 >= lo[None, :]) & (d2 <= hi[None, :])
    if normals is not None and cos_normal > 0.0:
        # n . radial = n.p - n.c - (q.a)(n.a); |n . radial| >= cos * |radial| = cos * sqrt(d2)
        nr = (
            _rows_dot(normals, points)[:, None]
            - normals @ hyp.center.T
            - along * (normals @ hyp.axis.T)
        )
        ok &= nr * nr >= (cos_normal * cos_normal) * d2
    return ok.sum(axis=0)


def inlier_mask(
    points: F64, normals: F64 | None, cyl: Cylinder, *, tol_m: float, cos_normal: float
) -> NDArray[np.bool_]:
    """Which points are inliers of one cylinder (same rule as :func:`count_inliers`)."""
    q = points - cyl.center
    along = q @ cyl.axis
    d2 = np.einsum("ij,ij->i", q, q) - along * along
    ok = (d2 >= max(cyl.radius - tol_m, 0.0) ** 2) & (d2 <= (cyl.radius + tol_m) ** 2)
    if normals is not None and cos_normal > 0.0:
        nr = np.einsum("ij,ij->i", normals, q) - along * (normals @ cyl.axis)
        ok &= nr * nr >= (cos_normal * cos_normal) * d2
    return ok


def normal_arc(normals: F64, axis: F64) -> float:
    """How far ``normals`` turn around ``axis``: the 5th-95th percentile span, radians.

    A cylinder's normals fan out around its axis; a plane's all point one way (span ~ 0).
    """
    if len(normals) < 3:
        return 0.0
    perp = normals - np.outer(normals @ axis, axis)
    mean = perp.sum(axis=0)
    if np.linalg.norm(mean) < 1e-12:
        return math.pi  # normals all round the axis cancel out: a full cylinder
    e1 = mean / np.linalg.norm(mean)
    e2 = np.cross(axis, e1)
    angle = np.arctan2(perp @ e2, perp @ e1)
    lo, hi = np.percentile(angle, [5.0, 95.0])
    return float(hi - lo)


def _basis(axis: F64) -> tuple[F64, F64]:
    """Two unit vectors perpendicular to ``axis`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def refine(points: F64, start: Cylinder, *, max_points: int, rng: np.random.Generator) -> Cylinder:
    """Least-squares cylinder through ``points`` (the inliers of ``start``).

    Minimises sum (distance to axis - r)^2 over the axis (2 tilt parameters), its position
    (2 parameters across the axis) and r itself, so the radius is a geometric, unbiased
    estimate (no algebraic fit on r^2, which is biased on partial arcs and can go negative).
    At most ``max_points`` points (a random subset) are used: more adds time, not accuracy.
    """
    if len(points) < 6:
        return start
    if len(points) > max_points:
        points = points[rng.choice(len(points), size=max_points, replace=False)]
    e1, e2 = _basis(start.axis)
    # Work relative to the start centre projected near the points, for conditioning.
    mid = start.center + float(np.mean((points - start.center) @ start.axis)) * start.axis
    q = points - mid

    def model(x: F64) -> tuple[F64, F64, float]:
        raw = start.axis + x[0] * e1 + x[1] * e2
        length = float(np.linalg.norm(raw))
        return x[2] * e1 + x[3] * e2, raw / length, length

    def parts(x: F64) -> tuple[F64, F64, F64, float]:
        c, axis, length = model(x)
        r = q - c
        along = r @ axis
        perp = r - along[:, None] * axis
        dist = np.maximum(np.linalg.norm(perp, axis=1), 1e-12)
        return perp / dist[:, None], along, dist, length

    def residuals(x: F64) -> F64:
        return parts(x)[2] - x[4]

    def jacobian(x: F64) -> F64:
        # d dist / d centre = -u; d dist / d axis = -(r.a) u / |raw| along e1, e2 (u = unit
        # radial direction, perpendicular to the axis).
        u, along, _, length = parts(x)
        ue1, ue2 = u @ e1, u @ e2
        return np.column_stack(
            [-along * ue1 / length, -along * ue2 / length, -ue1, -ue2, -np.ones(len(q))]
        )

    x0 = np.array([0.0, 0.0, 0.0, 0.0, start.radius])
    fit = least_squares(residuals, x0, jac=jacobian, method="lm", x_scale="jac", max_nfev=100)
    if not fit.success or not np.all(np.isfinite(fit.x)) or fit.x[4] <= 0.0:
        return start
    c, axis, _ = model(fit.x)
    if axis @ start.axis < 0:
        axis = -axis
    return Cylinder(mid + c, axis, float(fit.x[4]))
