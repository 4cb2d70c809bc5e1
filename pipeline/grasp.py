"""Pipeline C: grasp points from a stitched mast-camera cloud (thesis chapter 7, Table 7.1).

The robot grips a stalk several tens of centimetres above the ground, where the canopy is dense
and no ground is in view, so instead of whole stalks this pipeline looks for short, bright,
vertical stalk sections and returns points to grip. The steps (7.3, Figure 7.2):

1. prune everything the arm cannot reach (a reach sphere/cylinder, or a reachability callable
   such as the hardware's IK workspace test) and everything darker than RGB (70, 80, 40)
   (stalks are a lighter green than leaves under the flash), before anything expensive;
2. per-point normals in a 10 mm radius on what is left; drop points whose normal has a
   component along ``up`` above 0.2 (stalk surfaces face sideways);
3. slice the remaining points into overlapping layers, 2-D histograms of 1 cm bins, noise and
   seed thresholds from the cloud size (alpha = N / 200, beta = N / 100), 8-connected region
   growing (:mod:`pipeline.slices`, shared with pipeline B), region centroids back to 3-D;
4. move each centroid to the mean of its neighbours within 10 mm (a centroid that fell between
   a stalk and its leaf lands on the stalk) and keep it only if those neighbours are brighter
   than the cloud's mean colour (centroids on leaves are darker);
5. group the surviving centroids into stalks (near-vertical chains across slices), flag which
   the arm can reach, and order them for the arm planner: reachable first, nearest first.

:func:`detect_grasp_points` works on one cloud in any frame given its ``up`` vector;
:func:`detect_grasp_points_in_frames` stitches the mast camera's frames first (odometry-seeded
ICP, :mod:`pipeline.stitch`). Results are in the input cloud's frame (the first frame's for
stitched frames).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.cloud import PointCloud
from pipeline.errors import Cancelled, StalkbotError
from pipeline.filters import color_threshold, estimate_normals, voxel_downsample
from pipeline.grasp_params import (
    CloudStage,
    GraspParams,
    Reachability,
    ReachCylinder,
    ReachSphere,
    preset,
    unit_up,
)
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, GraspPoint, Stalk, Vec3
from pipeline.slices import SliceParams, slice_histograms
from pipeline.stitch import check_rigid, stitch_clouds

__all__ = [
    "GraspParams",
    "Pruned",
    "ReachCylinder",
    "ReachSphere",
    "Reachability",
    "Refined",
    "detect_grasp_points",
    "detect_grasp_points_in_frames",
    "group_into_stalks",
    "level_basis",
    "mean_brightness",
    "order_for_planner",
    "preset",
    "prune",
    "prune_frame",
    "reach_mask",
    "red_green_mask",
    "refine_centroids",
    "slice_centroids",
    "up_from_pose",
]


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
    """

    cloud: PointCloud
    kept: NDArray[np.intp]
    color_cloud: PointCloud
    color_kept: NDArray[np.intp]
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)

    def stage(self, name: CloudStage) -> PointCloud:
        """The cloud after the colour test (``"color"``) or after the normal test too."""
        return self.color_cloud if name == "color" else self.cloud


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
    if cloud.rgb is None:
        raise StalkbotError(
            "grasp point detection needs a coloured cloud (stalks are told from leaves by "
            "colour), but this cloud has no rgb"
        )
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
    color_cloud, ckept = color_threshold(reach_cloud, p.color_min_rgb)
    if p.min_red_green_ratio is not None:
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
    return Pruned(final, kept[upright], color_cloud, kept, counts, timings)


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
    levelled = PointCloud(cloud.xyz @ basis.T)
    z = levelled.xyz[:, 2]
    z0 = float(z.min())
    n_slices = p.n_slices
    if p.slices_cover_cloud:
        span = float(z.max()) - z0
        n_slices = max(1, min(100, math.ceil(max(0.0, span - p.thickness_m) / p.step_m) + 1))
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
    if cloud.rgb is None:
        raise StalkbotError("centroid refinement needs a coloured cloud")
    if k == 0 or len(cloud) == 0:
        return Refined(c, np.zeros(k, np.int64), np.full(k, np.nan), math.nan, np.zeros(k, bool))
    t = cKDTree(cloud.xyz)
    bright = cloud.rgb.astype(np.float64).mean(axis=1)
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
    keep = (n >= p.min_neighbors) & (np.nan_to_num(mean_b, nan=-1.0) > cloud_b)
    return Refined(c, n, mean_b, cloud_b, keep)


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
    return Stalk(base=_vec(base), top=_vec(top), radius=None, score=float(len(pts)))


def _vec(a: NDArray[np.float64]) -> Vec3:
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


def detect_grasp_points(
    cloud: PointCloud,
    params: GraspParams | None = None,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
    reachable: Reachability | None = None,
    arm_origin: ArrayLike | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> DetectionResult:
    """Grasp points of a (stitched) coloured cloud, in its frame (module docstring, steps 1-5).

    ``up`` is the vertical in the cloud's frame (for a camera frame with OpenCV axes on a level
    mast, about (0, -1, 0)). ``reachable`` maps points to whether the arm reaches them (the
    hardware's IK); without it ``params.reach`` decides, and without either every grasp
    point's ``reachable`` is None. ``arm_origin`` is where "nearest" is measured from: default
    the reach volume's centre, else the frame's origin (the camera, on the mast beside the
    arm). A cloud where nothing survives pruning gives an empty result with a ``reason``.
    """
    p = params or GraspParams()
    u = unit_up(up)
    timings: dict[str, float] = {}
    report(progress, 0.0, "pruning")
    check(cancel)
    pr = prune(cloud, p, up=u, reachable=reachable)
    timings.update(pr.timings_s)
    extra = {"counts": pr.counts}
    if len(pr.cloud) == 0:
        return DetectionResult(
            pipeline="grasp",
            timings_s=timings,
            params=p.model_dump(mode="json"),
            reason=_pruned_reason(pr.counts, p),
            **extra,
        )
    report(progress, 0.5, "slicing")
    check(cancel)
    t0 = time.perf_counter()
    centroids, slice_index = slice_centroids(pr.cloud, p, up=u)
    t1 = time.perf_counter()
    timings["slices"] = t1 - t0
    report(progress, 0.7, "refining centroids")
    check(cancel)
    ref = refine_centroids(
        centroids,
        pr.stage(p.neighbors_in),
        p,
        reference_brightness=p.brightness_factor * mean_brightness(pr.stage(p.mean_color_of)),
    )
    pos, sl = ref.positions[ref.keep], slice_index[ref.keep]
    t2 = time.perf_counter()
    timings["refine"] = t2 - t1
    extra["counts"] = {**pr.counts, "centroids": len(centroids), "bright": len(pos)}
    labels, stalks = group_into_stalks(pos, sl, p, up=u)
    if p.min_group_size > 1 and len(stalks):
        sizes = np.bincount(labels, minlength=len(stalks))
        big = np.flatnonzero(sizes >= p.min_group_size)
        keep = np.isin(labels, big)
        renumber = np.full(len(stalks), -1, dtype=np.int64)
        renumber[big] = np.arange(len(big))
        pos, labels = pos[keep], renumber[labels[keep]]
        stalks = [stalks[i] for i in big]
    reach = reach_mask(pos, p, u, reachable)
    origin = _arm_origin(arm_origin, p)
    order = order_for_planner(pos, reach, origin)
    points = [
        GraspPoint(
            position=_vec(pos[i]),
            stalk=int(labels[i]),
            reachable=None if reach is None else bool(reach[i]),
        )
        for i in order
    ]
    timings["group"] = time.perf_counter() - t2
    report(progress, 1.0, "done")
    reason = None if points else "no bright vertical stalk section found in the pruned cloud"
    return DetectionResult(
        pipeline="grasp",
        stalks=stalks,
        grasp_points=points,
        timings_s=timings,
        params=p.model_dump(mode="json"),
        reason=reason,
        **extra,
    )


def _arm_origin(arm_origin: ArrayLike | None, p: GraspParams) -> NDArray[np.float64]:
    if arm_origin is not None:
        return np.asarray(arm_origin, dtype=np.float64).reshape(3)
    if p.reach is not None:
        return np.asarray(p.reach.center_m, dtype=np.float64)
    return np.zeros(3)


def _pruned_reason(counts: dict[str, int], p: GraspParams) -> str:
    if counts["reach"] == 0:
        return f"all {counts['input']} points are outside the arm's reach"
    if counts["color"] == 0:
        return f"all {counts['reach']} points in reach are darker than RGB {tuple(p.color_min_rgb)}"
    return (
        f"all {counts['color']} bright points in reach have normals more than "
        f"{p.max_normal_up} along up (no vertical surface)"
    )


def prune_frame(frame: PointCloud, params: GraspParams) -> PointCloud:
    """The per-frame tests that may run before stitching (cheap, and they shrink the ICP):
    depth beyond ``frame_max_depth_m`` along the optical axis, and the colour test when
    ``color_before_stitch`` (a per-point test, so moving it before stitching changes nothing
    but the time)."""
    keep = np.ones(len(frame), dtype=bool)
    if params.frame_max_depth_m is not None:
        keep &= frame.xyz[:, 2] <= params.frame_max_depth_m
    if params.color_before_stitch:
        if frame.rgb is None:
            raise StalkbotError("grasp point detection needs coloured clouds; a frame has no rgb")
        keep &= (frame.rgb >= np.asarray(params.color_min_rgb, dtype=np.uint8)).all(axis=1)
        if params.min_red_green_ratio is not None:
            keep &= red_green_mask(frame.rgb, params.min_red_green_ratio)
    return frame if keep.all() else frame.select(keep)


def up_from_pose(pose: ArrayLike) -> NDArray[np.float64]:
    """World +z in the camera frame of ``pose`` (``T_world_camera``): ``R^T @ [0, 0, 1]``."""
    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4):
        raise StalkbotError(f"a pose must be a 4x4 matrix, got shape {t.shape}")
    return unit_up(t[:3, :3].T @ np.array([0.0, 0.0, 1.0]))


def detect_grasp_points_in_frames(
    frames: Sequence[PointCloud],
    odometry: ArrayLike,
    params: GraspParams | None = None,
    *,
    up: ArrayLike | None = None,
    reachable: Reachability | None = None,
    arm_origin: ArrayLike | None = None,
    reach_frame: int = 0,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> DetectionResult:
    """Stitch the mast camera's frames from wheel odometry (7.3), then :func:`detect_grasp_points`.

    ``odometry`` holds one ``T_world_camera`` per frame. Each frame is first cut by
    :func:`prune_frame`, the frames are stitched by ICP from the odometry (``params.stitch``,
    :func:`pipeline.stitch.stitch_clouds`) and, with ``params.voxel_m``, thinned to one point
    per voxel (five overlapping frames hold each surface up to five times). The result is in
    the first frame's camera frame. ``params.reach``, ``reachable`` and ``arm_origin`` are in
    the camera frame of frame ``reach_frame`` (0, the first, by default; -1 is the last, where
    the robot stopped to grasp), placed by the stitching; ``arm_origin`` defaults to that
    camera. ``up`` defaults to the world's +z seen from the first odometry pose
    (:func:`up_from_pose`).
    """
    p = params or GraspParams()
    t0 = time.perf_counter()
    n = len(frames)
    if not -n <= reach_frame < n:
        raise StalkbotError(f"reach_frame {reach_frame} is not a frame index for {n} frames")
    report(progress, 0.0, "pruning frames")
    check(cancel)
    odo = np.asarray(odometry, dtype=np.float64)
    if odo.ndim != 3 or odo.shape[0] != n:
        raise StalkbotError(f"got {n} frames but odometry of shape {odo.shape}; give one 4x4 each")
    odo = np.stack([check_rigid(m, f"odometry pose {i}") for i, m in enumerate(odo)])
    frames = [prune_frame(f, p) for f in frames]
    t1 = time.perf_counter()
    report(progress, 0.1, "stitching")
    stitching = "icp"
    try:
        st = stitch_clouds(frames, odo, p.stitch, cancel=cancel)
        stitched, poses = st.cloud, st.pose_arrays()
    except Cancelled:
        raise
    except StalkbotError as exc:
        # ICP refused a pair (too little overlap, or it slid off the odometry): the odometry
        # alone still places the frames to about a centimetre, which beats no result.
        stitching = f"odometry only ({exc})"
        poses = odo
        rel = [np.linalg.inv(odo[0]) @ t for t in odo]
        stitched = PointCloud.concatenate(
            [f.transformed(t) for f, t in zip(frames, rel, strict=True)]
        )
    t2 = time.perf_counter()
    merged = stitched if p.voxel_m is None else voxel_downsample(stitched, p.voxel_m)[0]
    t3 = time.perf_counter()
    u = up_from_pose(odo[0]) if up is None else unit_up(up)
    t_0k = np.linalg.inv(poses[0]) @ poses[reach_frame]  # frame k's camera in frame 0
    if p.reach is not None:
        center = t_0k[:3, :3] @ np.asarray(p.reach.center_m) + t_0k[:3, 3]
        p = p.model_copy(update={"reach": p.reach.model_copy(update={"center_m": _vec(center)})})
    reach0: Reachability | None = None
    if reachable is not None:
        t_k0 = np.linalg.inv(t_0k)
        inner = reachable

        def reach0(xyz: NDArray[np.float64]) -> NDArray[np.bool_]:
            return inner(xyz @ t_k0[:3, :3].T + t_k0[:3, 3])

    origin_k = np.zeros(3) if arm_origin is None else np.asarray(arm_origin, dtype=np.float64)
    origin0 = t_0k[:3, :3] @ origin_k.reshape(3) + t_0k[:3, 3]

    def sub(fraction: float, message: str) -> None:
        report(progress, 0.5 + 0.5 * fraction, message)

    res = detect_grasp_points(
        merged,
        p,
        up=u,
        reachable=reach0,
        arm_origin=origin0,
        progress=sub if progress is not None else None,
        cancel=cancel,
    )
    timings = {
        "prune_frames": t1 - t0,
        "stitch": t2 - t1,
        "voxel": t3 - t2,
        **res.timings_s,
        "total": time.perf_counter() - t0,
    }
    return res.model_copy(update={"timings_s": timings, "stitching": stitching})
