"""Cylinder geometry for pipeline A: pair sampling, batched two-point hypotheses, scoring, refit.

Everything here works on whole batches of hypotheses at once (numpy arrays with one row per
hypothesis), so the RANSAC loop in :mod:`pipeline.cylinder.detect` never runs Python code per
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

from pipeline.arrays import column_max, column_min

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
        lo = column_min(xyz)
        for shift in self.SHIFTS:
            cells = np.floor((xyz - lo) / cell_m + shift).astype(np.int64)
            dims = column_max(cells) + 1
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


@dataclass(frozen=True)
class ScoringCloud:
    """Points and normals with the per-point terms of the scoring formulas precomputed."""

    xyz: F64
    normals: F64
    pp: F64  # |p|^2
    pn: F64  # n . p

    @staticmethod
    def of(xyz: F64, normals: F64) -> ScoringCloud:
        return ScoringCloud(xyz, normals, _rows_dot(xyz, xyz), _rows_dot(normals, xyz))

    def take(self, index: NDArray[np.intp]) -> ScoringCloud:
        return ScoringCloud(self.xyz[index], self.normals[index], self.pp[index], self.pn[index])

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _inlier_table(
    cloud: ScoringCloud, hyp: Hypotheses, tol_m: float, cos_normal: float
) -> tuple[NDArray[np.bool_], F64]:
    """(M points x H hypotheses) inlier flags and squared distances to the axes."""
    h = len(hyp)
    ca = np.hstack([hyp.center, hyp.axis]).reshape(h, 2, 3).transpose(2, 1, 0).reshape(3, 2 * h)
    prod = (cloud.xyz @ ca).reshape(-1, 2, h)  # p.c and p.a for every pair, one BLAS call
    along = prod[:, 1] - _rows_dot(hyp.center, hyp.axis)[None, :]
    d2 = cloud.pp[:, None] - 2.0 * prod[:, 0] + _rows_dot(hyp.center, hyp.center)[None, :]
    d2 -= along * along
    ok = (d2 >= (np.maximum(hyp.radius - tol_m, 0.0) ** 2)[None, :]) & (
        d2 <= ((hyp.radius + tol_m) ** 2)[None, :]
    )
    if cos_normal > 0.0:
        # n . radial = n.p - n.c - (q.a)(n.a); |n . radial| >= cos * |radial| = cos * sqrt(d2)
        nprod = (cloud.normals @ ca).reshape(-1, 2, h)
        nr = cloud.pn[:, None] - nprod[:, 0] - along * nprod[:, 1]
        ok &= nr * nr >= (cos_normal * cos_normal) * d2
    return ok, d2


def score_hypotheses(
    cloud: ScoringCloud, hyp: Hypotheses, *, tol_m: float, cos_normal: float, msac: bool
) -> F64:
    """Score of every hypothesis on ``cloud`` (H hypotheses x M points at once).

    A point is an inlier when its distance to the cylinder surface is at most ``tol_m`` and,
    if ``cos_normal > 0``, its normal is within acos(cos_normal) of the cylinder's radial
    direction there (the two thresholds are separate, not a weighted sum as in PCL). The score
    is the inlier count (thesis Algorithm 1), or with ``msac`` each inlier counts
    1 - (distance / tol)^2 (MSAC), so a cylinder the points hug beats one that holds as many
    points loosely, e.g. one bridging two stalks that touch. Squared distances are expanded,
    |q|^2 - (q.a)^2 with q = p - c, into matrix products so BLAS does the work.
    """
    if len(hyp) == 0:
        return np.zeros(0)
    ok, d2 = _inlier_table(cloud, hyp, tol_m, cos_normal)
    if not msac:
        return ok.sum(axis=0).astype(np.float64)
    res = np.sqrt(np.maximum(d2, 0.0)) - hyp.radius[None, :]
    return np.where(ok, 1.0 - (res * res) / (tol_m * tol_m), 0.0).sum(axis=0)


def inlier_mask(
    cloud: ScoringCloud, cyl: Cylinder, *, tol_m: float, cos_normal: float
) -> NDArray[np.bool_]:
    """Which points are inliers of one cylinder (the rule of :func:`score_hypotheses`)."""
    hyp = Hypotheses(cyl.center[None, :], cyl.axis[None, :], np.array([cyl.radius]))
    return _inlier_table(cloud, hyp, tol_m, cos_normal)[0][:, 0]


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


def refine(
    points: F64,
    start: Cylinder,
    *,
    max_points: int,
    rng: np.random.Generator,
    robust_scale_m: float | None = None,
    max_iterations: int = 30,
) -> Cylinder:
    """Least-squares cylinder through ``points`` (the inliers of ``start``).

    Minimises sum rho(distance to axis - r) over the axis (2 tilt parameters), its position
    (2 parameters across the axis) and r itself, so the radius is a geometric estimate (no
    algebraic fit on r^2, which is biased on partial arcs and can go negative). rho is the
    square, or with ``robust_scale_m`` the soft-L1 loss 2 s^2 (sqrt(1 + (f/s)^2) - 1): points
    within the inlier band but off the stalk (a leaf edge, clutter) lie mostly outside the
    surface, and a plain square lets them inflate the radius. Solved by Levenberg-Marquardt
    with iteratively reweighted normal equations (5 x 5), analytic Jacobian.
    At most ``max_points`` points (a random subset) are used: more adds time, not accuracy.
    """
    if len(points) < 6:
        return start
    if len(points) > max_points:
        points = points[rng.integers(len(points), size=max_points)]
    e1, e2 = _basis(start.axis)
    # Work relative to the start centre projected near the points, for conditioning.
    mid = start.center + float(np.mean((points - start.center) @ start.axis)) * start.axis
    q = points - mid
    s2 = None if robust_scale_m is None else robust_scale_m * robust_scale_m

    def model(x: F64) -> tuple[F64, F64, float]:
        raw = start.axis + x[0] * e1 + x[1] * e2
        length = float(np.linalg.norm(raw))
        return x[2] * e1 + x[3] * e2, raw / length, length

    def evaluate(x: F64) -> tuple[F64, F64, F64 | None, float]:
        """Residuals, their Jacobian, the loss weights (None: all 1) and the cost at ``x``."""
        c, axis, length = model(x)
        r = q - c
        along = r @ axis
        perp = r - along[:, None] * axis
        dist = np.maximum(np.linalg.norm(perp, axis=1), 1e-12)
        f = dist - x[4]
        # d dist / d centre = -u; d dist / d axis = -(r.a) u / |raw| along e1, e2, with u the
        # unit radial direction (perpendicular to the axis).
        ue1, ue2 = (perp @ e1) / dist, (perp @ e2) / dist
        jac = np.column_stack(
            [-along * ue1 / length, -along * ue2 / length, -ue1, -ue2, -np.ones(len(q))]
        )
        if s2 is None:
            return f, jac, None, float(f @ f)
        root = np.sqrt(1.0 + f * f / s2)
        return f, jac, 1.0 / root, float(2.0 * s2 * (root - 1.0).sum())

    x = np.array([0.0, 0.0, 0.0, 0.0, start.radius])
    f, jac, w, cost = evaluate(x)
    damping = 1e-3
    for _ in range(max_iterations):
        jw = jac if w is None else jac * w[:, None]
        normal = jac.T @ jw
        grad = jw.T @ f
        try:
            step = -np.linalg.solve(normal + damping * np.diag(np.diag(normal)), grad)
        except np.linalg.LinAlgError:
            break
        trial = x + step
        f_t, jac_t, w_t, cost_t = evaluate(trial)
        if np.isfinite(cost_t) and cost_t <= cost:
            x, f, jac, w, cost = trial, f_t, jac_t, w_t, cost_t
            damping = max(damping * 0.3, 1e-9)
            if np.abs(step).max() < 1e-8:
                break
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    if not np.all(np.isfinite(x)) or x[4] <= 0.0:
        return start
    c, axis, _ = model(x)
    if axis @ start.axis < 0:
        axis = -axis
    return Cylinder(mid + c, axis, float(x[4]))
