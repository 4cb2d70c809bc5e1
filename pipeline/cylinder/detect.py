"""Pipeline A (thesis chapter 5): two-point cylinder RANSAC, repeated, with a plane vote.

Stages (each timed in the result):

1. **preprocess** (5.2): drop dark points (RGB all below 15), pass-through along the camera's
   optical axis (z), normals.
2. **ransac**, ``repeats`` times with fresh random draws: two-point hypotheses (Algorithm 1),
   rejected before scoring by axis angle from ``up`` and by radius limits, screened on a random
   subset of points; the best few are verified on a larger subset.
3. **refine**: each repeat's winner is refitted by least squares on its inliers: geometric
   distance to the axis minus r, soft-L1 loss, so the radius is neither the biased algebraic
   one nor inflated by clutter inside the inlier band (:func:`pipeline.cylinder.fit.refine`).
4. **vote** (Figure 5.3): every axis is intersected with the manipulation plane (normal
   ``up``, at ``plane_height_m`` along it); the axis with most other crossings within
   ``vote_radius_m`` is the target. Crossings are grouped into distinct stalks.

What an *iteration* is: one drawn pair of points, as in the thesis's loop (Algorithm 1 line 2),
whether or not its hypothesis survives the angle and radius checks. ``max_iterations`` caps the
draws of one repeat; with ``probability`` set, a repeat also stops once it has drawn
k = log(1 - p) / log(1 - w^2) pairs (Figure 5.2, n = 2), w being the best hypothesis's inlier
share on the screening subset so far. That k is conservative here: the second point is drawn
near the first, so it lies on the same stalk far more often than w suggests.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.cloud import PointCloud
from pipeline.cylinder.fit import (
    Cylinder,
    Hypotheses,
    PairSampler,
    ScoringCloud,
    inlier_mask,
    normal_arc,
    refine,
    score_hypotheses,
    two_point_hypotheses,
)
from pipeline.cylinder.params import CylinderParams
from pipeline.errors import StalkbotError
from pipeline.frontend.filters import pass_through, remove_dark
from pipeline.frontend.normals import estimate_normals
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, GraspPoint, Stalk

F64 = NDArray[np.float64]


@dataclass
class RepeatFit:
    """One RANSAC repeat's refined winner and where its axis crosses the manipulation plane."""

    cylinder: Cylinder
    inliers: int
    extent: tuple[float, float]  # inlier span along the axis from cylinder.center, metres
    crossing: F64
    draws: int


@dataclass
class CylinderDetection:
    """Everything pipeline A found, in the input cloud's frame."""

    result: DetectionResult
    fits: list[RepeatFit] = field(default_factory=list)
    votes: list[int] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)  # stalk index of each fit


def preprocess(cloud: PointCloud, params: CylinderParams) -> tuple[PointCloud, dict[str, float]]:
    """Thesis 5.2 filtering: dark points, pass-through on camera z, then normals."""
    timings: dict[str, float] = {}
    t = time.perf_counter()
    if cloud.rgb is not None:
        cloud, _ = remove_dark(cloud, params.dark_min_rgb)
    if params.pass_through_m is not None:
        cloud, _ = pass_through(cloud, 2, *params.pass_through_m)
    timings["filter"] = time.perf_counter() - t
    t = time.perf_counter()
    if len(cloud) >= 3:
        cloud = estimate_normals(cloud, k=params.normal_k)
    timings["normals"] = time.perf_counter() - t
    return cloud, timings


def _unit(v: ArrayLike) -> F64:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not np.isfinite(n) or n == 0.0:
        raise StalkbotError(f"up must be a non-zero 3-vector, got {v!r}")
    return a / n


def _draw_batch(
    xyz: F64,
    normals: F64,
    pairs: PairSampler | None,
    up: F64,
    size: int,
    p: CylinderParams,
    rng: np.random.Generator,
) -> Hypotheses:
    """``size`` drawn pairs -> the hypotheses that pass every check before scoring."""
    n = len(xyz)
    i1 = rng.integers(n, size=size)
    i2 = pairs.draw(i1, rng) if pairs is not None else rng.integers(n, size=size)
    hyp, valid = two_point_hypotheses(
        xyz[i1],
        normals[i1],
        xyz[i2],
        normals[i2],
        up,
        min_normal_sin=math.sin(p.min_pair_normal_angle_rad)
        if p.min_pair_normal_angle_rad
        else 1e-9,
    )
    valid &= i1 != i2
    valid &= hyp.axis @ up >= math.cos(p.max_axis_angle_rad)
    valid &= (hyp.radius >= p.radius_min_m) & (hyp.radius <= p.radius_max_m)
    if p.check_second_point:
        q = xyz[i2] - hyp.center
        along = np.einsum("ij,ij->i", q, hyp.axis)
        r2 = np.sqrt(np.maximum(np.einsum("ij,ij->i", q, q) - along * along, 0.0))
        valid &= np.abs(r2 - hyp.radius) <= p.inlier_distance_m
    return hyp.take(valid)


def _valid(cyl: Cylinder, up: F64, p: CylinderParams) -> bool:
    return bool(
        cyl.axis @ up >= math.cos(p.max_axis_angle_rad)
        and p.radius_min_m <= cyl.radius <= p.radius_max_m
    )


def ransac_once(
    cloud: ScoringCloud,
    pairs: PairSampler | None,
    up: F64,
    p: CylinderParams,
    rng: np.random.Generator,
) -> tuple[Cylinder, NDArray[np.bool_], int] | None:
    """One RANSAC run on centred points: the best cylinder, its inlier mask, pairs drawn."""
    xyz, normals = cloud.xyz, cloud.normals
    n = len(xyz)
    cos_n = math.cos(p.inlier_normal_angle_rad) if p.inlier_normal_angle_rad else 0.0
    tol = p.inlier_distance_m
    screen = rng.choice(n, size=min(n, p.screen_points), replace=False)
    subset = cloud.take(screen)
    best = Hypotheses(np.empty((0, 3)), np.empty((0, 3)), np.empty(0))
    best_counts = np.empty(0)
    draws, needed = 0, p.max_iterations
    while draws < needed:
        size = min(p.batch_size, needed - draws)
        hyp = _draw_batch(xyz, normals, pairs, up, size, p, rng)
        draws += size
        if len(hyp):
            counts = score_hypotheses(subset, hyp, tol_m=tol, cos_normal=cos_n, msac=p.msac)
            pool = Hypotheses(
                np.concatenate([best.center, hyp.center]),
                np.concatenate([best.axis, hyp.axis]),
                np.concatenate([best.radius, hyp.radius]),
            )
            all_counts = np.concatenate([best_counts, counts])
            keep = np.argsort(-all_counts, kind="stable")[: p.verify_top]
            best, best_counts = pool.take(keep), all_counts[keep]
        if p.probability is not None and len(best_counts) and best_counts[0] > 0:
            w = float(best_counts[0]) / len(screen)
            if w >= 1.0:
                break
            k = math.log(1.0 - p.probability) / math.log(1.0 - w * w)
            needed = min(p.max_iterations, max(p.batch_size, math.ceil(k)))
    if len(best) == 0:
        return None
    if n <= p.verify_points:
        counts = score_hypotheses(cloud, best, tol_m=tol, cos_normal=cos_n, msac=p.msac)
    else:
        idx = rng.integers(n, size=p.verify_points)  # repeats are harmless, and cheaper
        counts = score_hypotheses(cloud.take(idx), best, tol_m=tol, cos_normal=cos_n, msac=p.msac)
    for i in np.argsort(-counts, kind="stable"):
        winner = best.cylinder(int(i))
        mask = inlier_mask(cloud, winner, tol_m=tol, cos_normal=cos_n)
        if p.min_arc_rad == 0.0 or normal_arc(normals[mask], winner.axis) >= p.min_arc_rad:
            return winner, mask, draws
    return None


def _refine_fit(
    cloud: ScoringCloud,
    start: Cylinder,
    mask: NDArray[np.bool_],
    up: F64,
    p: CylinderParams,
    rng: np.random.Generator,
) -> tuple[Cylinder, NDArray[np.bool_]]:
    """Least squares on the inliers, which are then re-taken around the refined cylinder."""
    cos_n = math.cos(p.inlier_normal_angle_rad) if p.inlier_normal_angle_rad else 0.0
    new = refine(
        cloud.xyz[mask],
        start,
        max_points=p.refine_points,
        rng=rng,
        robust_scale_m=p.refine_robust_scale_m,
    )
    if not _valid(new, up, p):
        return start, mask
    new_mask = inlier_mask(cloud, new, tol_m=p.inlier_distance_m, cos_normal=cos_n)
    # A refit that loses many inliers slid off the stalk (onto a leaf edge, say): keep the start.
    if new_mask.sum() < 0.8 * mask.sum():
        return start, mask
    return new, new_mask


def _plane_crossing(cyl: Cylinder, up: F64, height: float) -> F64:
    s = (height - cyl.center @ up) / (cyl.axis @ up)
    return cyl.center + s * cyl.axis


def vote(crossings: F64, radius_m: float) -> NDArray[np.int64]:
    """Figure 5.3: for each crossing, how many others lie within ``radius_m`` of it."""
    if len(crossings) == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.linalg.norm(crossings[:, None, :] - crossings[None, :, :], axis=2)
    return (d <= radius_m).sum(axis=1) - 1


def cluster(crossings: F64, votes: NDArray[np.int64], radius_m: float) -> NDArray[np.intp]:
    """Group crossings into stalks: the most-voted unassigned one takes all within ``radius_m``.

    Returns the stalk index of every crossing; stalk 0 holds the most-voted crossing.
    """
    labels = np.full(len(crossings), -1, dtype=np.intp)
    order = np.lexsort((np.arange(len(votes)), -votes))
    label = 0
    for i in order:
        if labels[i] >= 0:
            continue
        near = (np.linalg.norm(crossings - crossings[i], axis=1) <= radius_m) & (labels < 0)
        labels[near] = label
        label += 1
    return labels


def detect_cylinders(
    cloud: PointCloud,
    *,
    up: ArrayLike = (0.0, 0.0, 1.0),
    plane_height_m: float | None = None,
    params: CylinderParams | None = None,
    seed: int | np.random.Generator | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> CylinderDetection:
    """Run pipeline A on ``cloud`` (see the module docstring); never raises for "no cylinder".

    ``up`` is the vertical in the cloud's frame; ``plane_height_m`` is the manipulation plane's
    height along ``up`` (default: the median height of the filtered cloud). An input with no
    acceptable cylinder gives a result with no stalks, ``target`` None and a ``reason``.

    Each result stalk is one cluster of repeats: base and top are its representative axis
    clipped to that fit's inliers, ``score`` its votes (other crossings within r_2D), plus the
    extra fields ``repeats`` (fits in the cluster), ``inliers`` and ``crossing`` (the axis at
    the manipulation plane: where the arm goes). Stalk 0, the target, holds the most-voted
    crossing, which is also the result's one grasp point. The result also records
    ``plane_height_m``, ``up``, ``points`` (after filtering) and ``draws`` (pairs drawn by the
    repeats that found a cylinder).
    """
    p = params or CylinderParams()
    upv = _unit(up)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    report(progress, 0.0, "filtering")
    filtered, timings = preprocess(cloud, p)
    check(cancel)

    def empty(reason: str) -> CylinderDetection:
        return CylinderDetection(
            DetectionResult(
                pipeline="cylinder",
                timings_s=timings,
                params=p.model_dump(mode="json"),
                reason=reason,
            )
        )

    if len(filtered) < max(p.min_inliers, 3):
        return empty(
            f"no cylinder found: {len(filtered)} points left after filtering, need at least "
            f"{max(p.min_inliers, 3)}"
        )
    assert filtered.normals is not None
    origin = filtered.xyz.mean(axis=0)
    xyz = filtered.xyz - origin  # centred: the expanded distance formulas stay precise
    normals = filtered.normals
    heights = xyz @ upv
    height = float(np.median(heights)) if plane_height_m is None else plane_height_m - origin @ upv
    t = time.perf_counter()
    scoring = ScoringCloud.of(xyz, normals)
    pairs = PairSampler(xyz, p.pair_cell_m) if p.pair_cell_m is not None else None
    timings["ransac"] = time.perf_counter() - t
    timings["refine"] = 0.0
    fits: list[RepeatFit] = []
    for r in range(p.repeats):
        check(cancel)
        report(progress, 0.05 + 0.9 * r / p.repeats, f"RANSAC repeat {r + 1}/{p.repeats}")
        t = time.perf_counter()
        found = ransac_once(scoring, pairs, upv, p, rng)
        timings["ransac"] += time.perf_counter() - t
        if found is None:
            continue
        t = time.perf_counter()
        cyl, mask, draws = found
        cyl, mask = _refine_fit(scoring, cyl, mask, upv, p, rng)
        timings["refine"] += time.perf_counter() - t
        if mask.sum() < p.min_inliers:
            continue
        along = (xyz[mask] - cyl.center) @ cyl.axis
        fits.append(
            RepeatFit(
                cyl,
                int(mask.sum()),
                (float(along.min()), float(along.max())),
                _plane_crossing(cyl, upv, height),
                draws,
            )
        )
    if not fits:
        return empty(
            f"no cylinder found: no hypothesis within {p.max_axis_angle_rad} rad of up with "
            f"radius {p.radius_min_m}-{p.radius_max_m} m and {p.min_inliers}+ inliers"
        )
    t = time.perf_counter()
    crossings = np.array([f.crossing for f in fits])
    votes = vote(crossings, p.vote_radius_m)
    labels = cluster(crossings, votes, p.cluster_radius_m)
    stalks: list[Stalk] = []
    for label in range(int(labels.max()) + 1):
        members = np.flatnonzero(labels == label)
        # The member with most votes (ties: most inliers) represents the stalk.
        rep = members[
            np.lexsort((-np.array([fits[i].inliers for i in members]), -votes[members]))[0]
        ]
        f = fits[rep]
        c = f.cylinder
        base = origin + c.center + f.extent[0] * c.axis
        top = origin + c.center + f.extent[1] * c.axis
        stalks.append(
            Stalk(
                base=tuple(base.tolist()),
                top=tuple(top.tolist()),
                radius=c.radius,
                score=float(votes[rep]),
                repeats=len(members),
                inliers=f.inliers,
                crossing=tuple((origin + f.crossing).tolist()),
            )  # type: ignore[arg-type]
        )
    timings["vote"] = time.perf_counter() - t
    report(progress, 1.0, "done")
    for f in fits:
        f.crossing = f.crossing + origin
        f.cylinder = Cylinder(f.cylinder.center + origin, f.cylinder.axis, f.cylinder.radius)
    result = DetectionResult(
        pipeline="cylinder",
        stalks=stalks,
        # Where the arm is sent (5.2): the target's axis at the manipulation plane.
        grasp_points=[GraspPoint(position=stalks[0].crossing, stalk=0)],  # type: ignore[attr-defined]
        target=0,
        timings_s=timings,
        params=p.model_dump(mode="json"),
        plane_height_m=height + float(origin @ upv),
        up=tuple(upv.tolist()),
        points=len(filtered),
        draws=int(sum(f.draws for f in fits)),
    )  # type: ignore[call-arg]
    return CylinderDetection(result, fits, votes.tolist(), labels.tolist())


__all__ = [
    "CylinderDetection",
    "PairSampler",
    "RepeatFit",
    "cluster",
    "detect_cylinders",
    "preprocess",
    "ransac_once",
    "vote",
]
