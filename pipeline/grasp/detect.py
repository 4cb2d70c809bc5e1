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
   growing (:mod:`pipeline.stalks.slices`, shared with pipeline B), region centroids back to 3-D;
4. move each centroid to the mean of its neighbours within 10 mm (a centroid that fell between
   a stalk and its leaf lands on the stalk) and keep it only if those neighbours are brighter
   than the cloud's mean colour (centroids on leaves are darker);
5. group the surviving centroids into stalks (near-vertical chains across slices), flag which
   the arm can reach, and order them for the arm planner: reachable first, nearest first.

:func:`detect_grasp_points` works on one cloud in any frame given its ``up`` vector;
:func:`detect_grasp_points_in_frames` stitches the mast camera's frames first (odometry-seeded
ICP, :mod:`pipeline.frontend.stitch`). Results are in the input cloud's frame (the first frame's for
stitched frames).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.cloud import PointCloud, apply_rigid
from pipeline.errors import StalkbotError
from pipeline.frontend.filters import voxel_downsample
from pipeline.frontend.stitch import PairFit, check_rigid, register_clouds
from pipeline.grasp.check import check_grasp_points
from pipeline.grasp.params import (
    GraspParams,
    Reachability,
    unit_up,
)
from pipeline.grasp.steps import (
    group_into_stalks,
    level_basis,
    mean_brightness,
    onto_axis,
    order_for_planner,
    prune,
    reach_mask,
    red_green_mask,
    refine_centroids,
    slice_centroids,
    vec3,
)
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, GraspPoint, Stalk


def detect_grasp_points(
    cloud: PointCloud,
    params: GraspParams | None = None,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
    reachable: Reachability | None = None,
    arm_origin: ArrayLike | None = None,
    viewpoints: NDArray[np.float64] | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> DetectionResult:
    """Grasp points of a (stitched) coloured cloud, in its frame (module docstring, steps 1-5).

    ``up`` is the vertical in the cloud's frame (for a camera frame with OpenCV axes on a level
    mast, about (0, -1, 0)). ``reachable`` maps points to whether the arm reaches them (the
    hardware's IK); without it ``params.reach`` decides, and without either every grasp
    point's ``reachable`` is None. ``arm_origin`` is where "nearest" is measured from: default
    the reach volume's centre, else the frame's origin (the camera, on the mast beside the
    arm). ``viewpoints`` ((K, 3), default the frame's origin) are the cameras that saw the
    cloud, for the grasp-point check (``params.check``, :mod:`pipeline.grasp.check`). A cloud
    where nothing survives pruning gives an empty result with a ``reason``.
    """
    p = params or GraspParams()
    u = unit_up(up)
    timings: dict[str, float] = {}
    report(progress, 0.0, "pruning")
    check(cancel)
    pr = prune(cloud, p, up=u, reachable=reachable)
    timings.update(pr.timings_s)
    extra: dict[str, Any] = {"counts": pr.counts}
    warnings = list(pr.warnings)
    if warnings:
        extra["warnings"] = warnings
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
    pos = onto_axis(pos, pr.cloud, p, up=u)
    t2 = time.perf_counter()
    timings["refine"] = t2 - t1
    extra["counts"] = {**pr.counts, "centroids": len(centroids), "bright": len(pos)}
    labels, stalks = group_into_stalks(pos, sl, p, up=u)
    if p.min_group_size > 1 and len(stalks):
        sizes = np.bincount(labels, minlength=len(stalks))
        keep = np.isin(labels, np.flatnonzero(sizes >= p.min_group_size))
        pos, sl = pos[keep], sl[keep]
        stalks, labels = _kept_stalks(stalks, labels[keep])
    timings["group"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    confidence: NDArray[np.float64] | None = None
    if p.check is not None and len(pos):
        report(progress, 0.85, "checking grasp points")
        check(cancel)
        outcome = check_grasp_points(
            pos, labels, sl, pr.color_cloud, level_basis(u), p.check, viewpoints
        )
        warnings += outcome.warnings
        extra["dropped_grasp_points"] = [
            {"position": vec3(pos[i]), "stalk": int(labels[i]),
             "confidence": round(float(outcome.confidence[i]), 3), "reason": outcome.reasons[i]}
            for i in np.flatnonzero(~outcome.keep)
        ]  # fmt: skip
        keep = outcome.keep
        pos, labels, confidence = pos[keep], labels[keep], outcome.confidence[keep]
        stalks, labels = _kept_stalks(stalks, labels)
        timings["check"] = time.perf_counter() - t3
    reach = reach_mask(pos, p, u, reachable)
    origin = _arm_origin(arm_origin, p)
    order = order_for_planner(pos, reach, origin)
    points = [
        GraspPoint(
            position=vec3(pos[i]),
            stalk=int(labels[i]),
            reachable=None if reach is None else bool(reach[i]),
            confidence=None if confidence is None else round(float(confidence[i]), 3),
        )
        for i in order
    ]
    report(progress, 1.0, "done")
    reason = None if points else "no bright vertical stalk section found in the pruned cloud"
    if not points and extra.get("dropped_grasp_points"):
        reason = (
            f"every one of the {len(extra['dropped_grasp_points'])} grasp points found failed "
            "the stalk check (see dropped_grasp_points)"
        )
    if warnings:
        extra["warnings"] = warnings
    return DetectionResult(
        pipeline="grasp",
        stalks=stalks,
        grasp_points=points,
        timings_s=timings,
        params=p.model_dump(mode="json"),
        reason=reason,
        **extra,
    )


def _kept_stalks(
    stalks: list[Stalk], labels: NDArray[np.int64]
) -> tuple[list[Stalk], NDArray[np.int64]]:
    """The stalks that still have a grasp point, in order, and the points' labels renumbered
    to them."""
    used = np.unique(labels)
    renumber = np.full(len(stalks), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    return [stalks[i] for i in used], renumber[labels]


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


def prune_frame(frame: PointCloud, params: GraspParams) -> tuple[PointCloud, PointCloud]:
    """A frame cut before stitching: (points for the ICP, points for detection).

    Both lose what lies deeper than ``frame_max_depth_m`` along the optical axis. The ICP copy
    keeps every colour (leaves and soil hold the frames together) and, with
    ``icp_max_points``, is thinned by a regular stride to at most that many points (the ICP
    samples a voxel grid from them anyway). The detection copy keeps the
    points passing the colour tests: per-point tests, so running them before stitching changes
    nothing but the time. A frame without colour keeps every near point for detection (the
    detection then warns that it told stalks by shape alone).
    """
    near = np.ones(len(frame), dtype=bool)
    if params.frame_max_depth_m is not None:
        near = frame.xyz[:, 2] <= params.frame_max_depth_m
    icp_index = np.flatnonzero(near)
    if params.icp_max_points is not None and len(icp_index) > params.icp_max_points:
        icp_index = icp_index[:: math.ceil(len(icp_index) / params.icp_max_points)]
    if frame.rgb is None:
        return frame.select(icp_index), frame.select(np.flatnonzero(near))
    bright = near & (frame.rgb >= np.asarray(params.color_min_rgb, dtype=np.uint8)).all(axis=1)
    if params.color_max_rgb is not None:
        bright &= (frame.rgb <= np.asarray(params.color_max_rgb, dtype=np.uint8)).all(axis=1)
    if params.min_red_green_ratio is not None:
        bright &= red_green_mask(frame.rgb, params.min_red_green_ratio)
    return frame.select(icp_index), frame.select(bright)


def stitch_frames(
    frames: Sequence[PointCloud],
    odometry: NDArray[np.float64],
    params: GraspParams,
    *,
    cancel: CancelToken | None = None,
) -> tuple[list[NDArray[np.float64]], list[PairFit]]:
    """Each frame's pose in the first camera's frame, by ICP of consecutive pairs started from
    the odometry (:func:`pipeline.frontend.stitch.register_clouds`, ``params.stitch``), and
    each pair's report.

    A pair ICP could not improve on (too little overlap, or ICP slid far from the odometry,
    e.g. a leaf in front of the lens) keeps the odometry's relative pose, which is within a few
    centimetres, instead of failing the run; its report says so.
    """
    poses, pairs = register_clouds(frames, odometry, params.stitch, cancel=cancel)
    inv0 = np.linalg.inv(poses[0])
    return [np.eye(4), *(inv0 @ t for t in poses[1:])], pairs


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
    :func:`prune_frame`, the frames are placed by ICP from the odometry (``params.stitch``,
    :func:`stitch_frames`), their bright points merged and, with ``params.voxel_m``, thinned
    to one point per voxel (overlapping frames hold each surface several times). The result is in
    the first frame's camera frame. ``params.reach``, ``reachable`` and ``arm_origin`` are in
    the camera frame of frame ``reach_frame`` (0, the first, by default; -1 is the last, where
    the robot stopped to grasp), placed by the stitching; ``arm_origin`` defaults to that
    camera. ``up`` defaults to the world's +z seen from the first odometry pose
    (:func:`up_from_pose`). The result's ``stitch_pairs`` holds each pair's report
    (:class:`~pipeline.frontend.stitch.PairFit` without its transform) and ``stitch_notes``
    one line per frame that kept its odometry, and why (empty when ICP placed every frame).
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
    cut = [prune_frame(f, p) for f in frames]
    t1 = time.perf_counter()
    report(progress, 0.1, "stitching")
    chain, pairs = stitch_frames([c[0] for c in cut], odo, p, cancel=cancel)
    stitched = PointCloud.concatenate(
        [PointCloud(apply_rigid(c[1].xyz, t), c[1].rgb) for c, t in zip(cut, chain, strict=True)]
    )
    t2 = time.perf_counter()
    merged = stitched if p.voxel_m is None else voxel_downsample(stitched, p.voxel_m)[0]
    t3 = time.perf_counter()
    u = up_from_pose(odo[0]) if up is None else unit_up(up)
    t_0k = chain[reach_frame]  # frame k's camera in frame 0
    if p.reach is not None:
        center = t_0k[:3, :3] @ np.asarray(p.reach.center_m) + t_0k[:3, 3]
        p = p.model_copy(update={"reach": p.reach.model_copy(update={"center_m": vec3(center)})})
    reach0: Reachability | None = None
    if reachable is not None:
        t_k0 = np.linalg.inv(t_0k)
        inner = reachable

        def reach0(xyz: NDArray[np.float64]) -> NDArray[np.bool_]:
            return inner(apply_rigid(xyz, t_k0))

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
        viewpoints=np.stack([t[:3, 3] for t in chain]),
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
    total, bright = sum(len(f) for f in frames), sum(len(c[1]) for c in cut)
    counts = {"frames_input": total, "frames_bright": bright, **res.model_extra["counts"]}
    update = {
        "timings_s": timings,
        "stitch_pairs": [q.model_dump(mode="json", exclude={"transform"}) for q in pairs],
        "stitch_notes": [f"frame {q.index}: {q.reason}" for q in pairs if not q.accepted],
        "counts": counts,
    }
    if bright == 0:
        depth = "" if p.frame_max_depth_m is None else f" within {p.frame_max_depth_m} m"
        update["reason"] = (
            f"none of the {total} points of the {n} frames{depth} passes the colour test "
            f"(RGB >= {tuple(p.color_min_rgb)})"
        )
    return res.model_copy(update=update)
