"""The steps of pipeline C (thesis chapter 7), each usable on its own.

:mod:`pipeline.grasp.detect` chains them: :func:`prune` (reach, colour, per-point normals and their
direction), :func:`slice_centroids` (slices, cloud-size thresholds, region growing, shared with
pipeline B through :mod:`pipeline.stalks.slices`), :func:`refine_centroids` (mean of the neighbours
within 10 mm, brightness test), :func:`group_into_stalks` and :func:`order_for_planner`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.cloud import PointCloud, apply_rigid
from pipeline.frontend.filters import color_threshold
from pipeline.frontend.normals import estimate_normals
from pipeline.grasp.params import CloudStage, GraspParams, Reachability, unit_up
from pipeline.results import Stalk, Vec3
from pipeline.stalks.params import SliceParams
from pipeline.stalks.slices import slice_histograms


def level_basis(up: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows e1, e2, up: an orthonormal right-handed basis whose third axis is ``up``.

    ``xyz @ basis.T`` levels a cloud (``up`` becomes +z); ``levelled @ basis`` maps back.
    """
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - (helper @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.vstack([e1, e2, up])


@dataclass(frozen=True, eq=False)
class Pruned:
    """What is left after pruning (steps 1-2), with normals.

    Attributes:
        cloud: the points kept by every pruning step, with normals.
        kept: (M,) indices of those points in the input cloud.
        color_cloud: the points kept by the reach and colour steps (with normals), the cloud
            whose mean colour the brightness test compares against.
        color_kept: (K,) indices of ``color_cloud``'s points in the input cloud.
        counts: points left after each step (``input``, ``reach``, ``color``, ``normals``).
        timings_s: seconds per step.
        warnings: what was skipped (the colour tests, for a cloud without colour).
    """

    cloud: PointCloud
    kept: NDArray[np.intp]
    color_cloud: PointCloud
    color_kept: NDArray[np.intp]
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def stage(self, name: CloudStage) -> PointCloud:
        """The cloud after the colour test (``"color"``) or after the normal test too."""
        return self.color_cloud if name == "color" else self.cloud


NO_COLOUR_WARNING = (
    "the cloud has no colour: the colour tests (Table 7.1's color_min, the brightness test, the "
    "check's colour) were skipped, so leaves are told from stalks by shape alone"
)


def red_green_mask(rgb: NDArray[np.uint8], ratio: float) -> NDArray[np.bool_]:
    """Points whose red is at least ``ratio`` times their green (stalks are yellower)."""
    return rgb[:, 0].astype(np.float64) >= ratio * rgb[:, 1].astype(np.float64)


def mean_brightness(cloud: PointCloud) -> float:
    """Mean over points of the mean of R, G, B (0-255); NaN for an empty or colourless cloud."""
    if cloud.rgb is None or len(cloud) == 0:
        return math.nan
    return float(cloud.rgb.astype(np.float64).mean())


def reach_mask(
    xyz: NDArray[np.float64],
    params: GraspParams,
    up: NDArray[np.float64],
    reachable: Reachability | None = None,
) -> NDArray[np.bool_] | None:
    """Which points the arm can reach: the callable if given, else the reach volume, else None."""
    if reachable is not None:
        mask = np.asarray(reachable(xyz), dtype=bool).reshape(-1)
        if mask.shape != (len(xyz),):
            raise ValueError(f"reachable() returned shape {mask.shape} for {len(xyz)} points")
        return mask
    if params.reach is not None:
        return params.reach.contains(xyz, up)
    return None


def prune(
    cloud: PointCloud,
    params: GraspParams | None = None,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
    reachable: Reachability | None = None,
) -> Pruned:
    """Steps 1-2: reach, colour, per-point normals, normal direction (module docstring).

    The reach step uses ``params.reach`` when set (cheap), else the ``reachable`` callable,
    else keeps everything.
    """
    p = params or GraspParams()
    u = unit_up(up)
    warnings = []
    if cloud.rgb is None:
        warnings.append(NO_COLOUR_WARNING)
    timings: dict[str, float] = {}
    counts = {"input": len(cloud)}
    t0 = time.perf_counter()
    if p.reach is not None:
        inside = p.reach.contains(cloud.xyz, u)
    elif reachable is not None:
        inside = reach_mask(cloud.xyz, p, u, reachable)
    else:
        inside = None
    kept = np.arange(len(cloud), dtype=np.intp) if inside is None else np.flatnonzero(inside)
    reach_cloud = cloud if inside is None else cloud.select(kept)
    counts["reach"] = len(kept)
    t1 = time.perf_counter()
    timings["prune_reach"] = t1 - t0
    if reach_cloud.rgb is None:
        color_cloud, ckept = reach_cloud, np.arange(len(reach_cloud), dtype=np.intp)
    else:
        color_cloud, ckept = color_threshold(reach_cloud, p.color_min_rgb, p.color_max_rgb)
    if p.min_red_green_ratio is not None and color_cloud.rgb is not None:
        yellowish = red_green_mask(color_cloud.rgb, p.min_red_green_ratio)  # type: ignore[arg-type]
        color_cloud, ckept = color_cloud.select(yellowish), ckept[yellowish]
    kept = kept[ckept]
    counts["color"] = len(kept)
    t2 = time.perf_counter()
    timings["prune_color"] = t2 - t1
    if len(color_cloud):
        color_cloud = estimate_normals(color_cloud, radius_m=p.normal_radius_m, k=p.normal_max_nn)
        upright = np.abs(color_cloud.normals @ u) <= p.max_normal_up  # type: ignore[operator]
    else:
        color_cloud = color_cloud.with_normals(np.empty((0, 3)))
        upright = np.zeros(0, dtype=bool)
    final = color_cloud.select(upright)
    counts["normals"] = len(final)
    timings["normals"] = time.perf_counter() - t2
    return Pruned(final, kept[upright], color_cloud, kept, counts, timings, warnings)


def slice_centroids(
    cloud: PointCloud, params: GraspParams | None = None, *, up: ArrayLike = (0.0, 0.0, 1.0)
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Step 3: region centroids of every slice, in the cloud's frame, and their slice numbers.

    Slices start at the cloud's lowest point along ``up`` (no ground is in view in chapter 7);
    alpha and beta are the cloud's size over the Table 7.1 factors; bins count points (the
    normal test already removed non-vertical surfaces, so bins are not normal-weighted).
    """
    p = params or GraspParams()
    u = unit_up(up)
    if len(cloud) == 0:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    basis = level_basis(u)
    rot = np.eye(4)
    rot[:3, :3] = basis
    levelled = PointCloud(apply_rigid(cloud.xyz, rot))
    z = levelled.xyz[:, 2]
    z0 = float(z.min())
    n_slices = p.n_slices
    sp = SliceParams(
        n_slices=n_slices,
        step_m=p.step_m,
        thickness_m=p.thickness_m,
        bin_m=p.bin_m,
        base_z_m=z0,
        normal_weighting=False,
        threshold_mode="cloud_size",
        noise_factor=p.noise_factor,
        hotspot_factor=p.hotspot_factor,
    )
    layers = slice_histograms(levelled, sp)
    cents = [s.centroids for s in layers]
    index = [np.full(len(s.centroids), s.index, dtype=np.int64) for s in layers]
    levelled_c = np.concatenate(cents) if cents else np.empty((0, 3))
    return levelled_c @ basis, np.concatenate(index) if index else np.empty(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Refined:
    """Step 4's outcome for each centroid.

    Attributes:
        positions: (K, 3) centroids moved to the mean of their neighbours (unmoved if none).
        n_neighbors: (K,) neighbours within the radius at the last step.
        brightness: (K,) mean RGB brightness (0-255) of those neighbours, NaN if none.
        cloud_brightness: the brightness they had to beat.
        keep: (K,) enough neighbours and brighter than the cloud.
    """

    positions: NDArray[np.float64]
    n_neighbors: NDArray[np.int64]
    brightness: NDArray[np.float64]
    cloud_brightness: float
    keep: NDArray[np.bool_]


def refine_centroids(
    centroids: ArrayLike,
    cloud: PointCloud,
    params: GraspParams | None = None,
    *,
    reference_brightness: float | None = None,
) -> Refined:
    """Step 4: move centroids to their neighbours' mean, keep those brighter than the cloud.

    Neighbours are the points of ``cloud`` within ``neighbor_radius_m``; the move is repeated
    ``refine_iterations`` times (the thesis does it once). Brightness is the mean of R, G, B;
    the neighbours must beat ``reference_brightness`` (default: ``cloud``'s mean).
    """
    p = params or GraspParams()
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3).copy()
    k = len(c)
    if k == 0 or len(cloud) == 0:
        return Refined(c, np.zeros(k, np.int64), np.full(k, np.nan), math.nan, np.zeros(k, bool))
    t = cKDTree(cloud.xyz)
    # Without colour every point is as bright as the reference: only the neighbour count tests.
    bright = np.zeros(len(cloud)) if cloud.rgb is None else cloud.rgb.astype(np.float64).mean(1)
    n = np.zeros(k, dtype=np.int64)
    mean_b = np.full(k, np.nan)
    for _ in range(p.refine_iterations):
        groups = t.query_ball_point(c, p.neighbor_radius_m)
        n = np.array([len(g) for g in groups], dtype=np.int64)
        for i, g in enumerate(groups):
            if g:
                c[i] = cloud.xyz[g].mean(axis=0)
                mean_b[i] = bright[g].mean()
    cloud_b = float(bright.mean()) if reference_brightness is None else reference_brightness
    keep = n >= p.min_neighbors
    if cloud.rgb is not None:
        keep &= np.nan_to_num(mean_b, nan=-1.0) > cloud_b
    return Refined(c, n, mean_b, cloud_b, keep)


def onto_axis(
    positions: ArrayLike,
    cloud: PointCloud,
    params: GraspParams,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
) -> NDArray[np.float64]:
    """Move grasp points from a stalk's visible surface onto its axis (``params.axis_radius_m``).

    Around each point, the neighbours within ``2 * neighbor_radius_m`` with their outward
    normals n give, across the stalk (perpendicular to ``up``), p_i = c + r n_i: a linear least
    squares in the axis point c and the radius r. A radius outside the bounds (a flat leaf, too
    few points) falls back to ``axis_default_radius_m``. The height along ``up`` is kept.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if params.axis_radius_m is None or len(pos) == 0 or cloud.normals is None or not len(cloud):
        return pos.copy()
    r_lo, r_hi = params.axis_radius_m
    basis = level_basis(unit_up(up))
    flat_xyz = cloud.xyz @ basis[:2].T
    flat_n = cloud.normals @ basis[:2].T
    out = pos.copy()
    for i, g in enumerate(cKDTree(cloud.xyz).query_ball_point(pos, 2 * params.neighbor_radius_m)):
        n = flat_n[g]
        length = np.linalg.norm(n, axis=1)
        ok = length > 0.5  # normals pointing across the stalk, not up or down
        if ok.sum() < 3:
            continue
        n = n[ok] / length[ok, None]
        a = np.column_stack([np.ones(len(n)), np.zeros(len(n)), n[:, 0]])
        b = np.column_stack([np.zeros(len(n)), np.ones(len(n)), n[:, 1]])
        lhs = np.vstack([a, b])
        rhs = np.concatenate([flat_xyz[g][ok, 0], flat_xyz[g][ok, 1]])
        (cx, cy, r), *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        mean_n = n.mean(axis=0)
        mean_n /= max(float(np.linalg.norm(mean_n)), 1e-12)
        if not r_lo <= r <= r_hi:
            r = params.axis_default_radius_m
            cx, cy = flat_xyz[g][ok].mean(axis=0) - r * mean_n
        shift = np.array([cx, cy]) - pos[i] @ basis[:2].T
        out[i] = pos[i] + shift @ basis[:2]
    return out


def group_into_stalks(
    points: ArrayLike,
    slice_index: ArrayLike,
    params: GraspParams | None = None,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
) -> tuple[NDArray[np.int64], list[Stalk]]:
    """Step 5: chain grasp points across slices into stalks.

    Two points at most ``group_max_gap`` slices apart (and not in the same slice) belong to
    the same stalk when their horizontal offset is at most ``group_link_m`` plus
    ``tan(group_cone_rad)`` times their height difference (a near-vertical chain, Table 6.1's
    rho and theta); stalks are the connected chains. Each
    stalk's axis is the least-squares line of its points (horizontal position as a linear
    function of height) from the lowest to the highest; a one-point stalk is a vertical segment
    one slice thick around its point. Returns each point's stalk number and the stalks, ordered
    by their first point.
    """
    p = params or GraspParams()
    u = unit_up(up)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sl = np.asarray(slice_index, dtype=np.int64).reshape(-1)
    k = len(pts)
    if k == 0:
        return np.empty(0, dtype=np.int64), []
    h = pts @ u
    flat = pts - h[:, None] * u
    horiz = np.linalg.norm(flat[:, None, :] - flat[None, :, :], axis=2)
    dh = np.abs(h[:, None] - h[None, :])
    gap = np.abs(sl[:, None] - sl[None, :])
    linked = (
        (gap >= 1)
        & (gap <= p.group_max_gap)
        & (horiz <= p.group_link_m + math.tan(p.group_cone_rad) * dh)
    )
    i, j = np.nonzero(np.triu(linked, 1))
    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(k, k))
    _, comp = connected_components(graph, directed=False)
    # Renumber in order of first appearance so stalk numbers follow the input order.
    _, first = np.unique(comp, return_index=True)
    order = np.argsort(first)
    renumber = np.empty(len(first), dtype=np.int64)
    renumber[order] = np.arange(len(first))
    labels = renumber[np.unique(comp, return_inverse=True)[1]]
    stalks = []
    for s in range(len(first)):
        members = np.flatnonzero(labels == s)
        stalks.append(_stalk_line(pts[members], h[members], u, p.thickness_m))
    return labels, stalks


def _stalk_line(
    pts: NDArray[np.float64], h: NDArray[np.float64], up: NDArray[np.float64], thickness: float
) -> Stalk:
    lo, hi = float(h.min()), float(h.max())
    if hi - lo < 1e-6:
        mid = pts.mean(axis=0)
        base, top = mid - 0.5 * thickness * up, mid + 0.5 * thickness * up
    else:
        # Least squares p(h) = a + b h for the horizontal position, evaluated at the extremes.
        a_mat = np.column_stack([np.ones_like(h), h])
        coef, *_ = np.linalg.lstsq(a_mat, pts - h[:, None] * up, rcond=None)
        base = coef[0] + coef[1] * lo + lo * up
        top = coef[0] + coef[1] * hi + hi * up
    return Stalk(base=vec3(base), top=vec3(top), radius=None, score=float(len(pts)))


def vec3(a: NDArray[np.float64]) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


def order_for_planner(
    positions: NDArray[np.float64],
    reachable: NDArray[np.bool_] | None,
    origin: NDArray[np.float64],
) -> NDArray[np.intp]:
    """Indices ordering grasp points as the arm planner takes them: reachable, then nearest.

    Unknown reachability (no reach model) orders by distance alone.
    """
    dist = np.linalg.norm(positions - origin, axis=1)
    if reachable is None:
        return np.argsort(dist, kind="stable")
    return np.lexsort((dist, ~reachable))
