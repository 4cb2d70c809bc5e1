"""Pipeline B: stalks from a stitched cloud (thesis chapter 6, Algorithm 2, Table 6.1).

Steps (:func:`detect_stalks`): level the cloud (ground z = 0, +z up;
:mod:`pipeline.frontend.level`), estimate normals, slice and histogram it
(:mod:`pipeline.stalks.slices`), then search upward cones from the region centroids of the
lowest slices and fit lines through the centroids
(:func:`pipeline.stalks.lines.find_stalk_lines`); stalks are reported in the input cloud's frame.

Line search as published (6.1.3): for each base centroid C in slices 0-1, the candidates S are
the centroids above C inside the cone of half-angle ``cone_angle_rad`` (0.2 rad) around the
vertical through C. For every c in S, the line C-c counts the centroids of S (and C) within
``inlier_m`` (0.025 m); the line with most inliers wins, ties to the smaller sum of squared
distances; a stalk needs at least ``min_inliers`` (4). Our reading of two points the thesis
leaves open: C counts as one of the inliers, and a centroid that already belongs to an accepted
stalk is not used again as a base (otherwise the slice-0 and slice-1 centroids of one stalk
would each report it).

Parameter sets: ``thesis`` (Table 6.1 as printed, alpha/beta absolute point counts), ``published``
(the same method, alpha/beta scaled with the cloud's size, :meth:`StalkParams.published`) and
``default`` (:meth:`StalkParams.improved`, what the CLI uses), which adds these improvements:

- the cloud is thinned to ``voxel_m`` first (speed; and an even density for the histograms);
- density-independent thresholds (``threshold_mode="density"`` in :mod:`pipeline.stalks.slices`);
- regions holding several density peaks (touching stalks, tillers) are split, and a region's
  centre is its densest spot rather than its mean (which leaves pull off the stalk);
- lines are scored MSAC-style (each inlier centroid counts 1 - (d / rho)^2), so the line
  through the centres wins over one that merely passes near as many of them;
- the line is refitted to its inlier centroids (least squares, trimmed to ``refit_inlier_m``)
  instead of the first pair; trimmed centroids stay free for a neighbouring stalk;
- centroids get the mean height of their region's points instead of the slice's mid height;
- near-duplicate stalks (axes within ``dedupe_m`` at two heights) are merged, keeping the one
  with more inliers;
- the best line over all bases is accepted first, not the first base's (``best_first``): in a
  clump of stalks the line from the first base reached can borrow a neighbour's upper
  centroids and leave the neighbour too few;
- 16 thinner slices, 0.1 m every 0.05 m up to 0.85 m, instead of 6 of 0.2 m every 0.1 m: twice
  the centroids along a stalk, so a stalk seen over 0.25 m still makes ``min_inliers`` (5),
  and bases from the lower half (the 8 lowest, up to 0.45 m: a stalk hidden behind dead
  leaves at the ground or below the view still has a base);
- each stalk is checked and sized against the cloud with a cylinder fit
  (:func:`pipeline.stalks.fit.fit_stalk_cylinder`): a candidate whose nearby points do not
  wrap around a thin axis (a vertical leaf) is dropped, the fitted radius is reported, and so
  is the fitted axis (``report_axis``; the centroids lie on the visible surface, a radius in
  front of it, so the fitted axis lies much nearer the true one);
- clumps (issue 16): a slice region wider than one stalk whose points' normals vote for two or
  three stalk axes is split into one centroid per axis (``slices.circle_split``,
  :mod:`pipeline.stalks.clumps`; the density-peak split cannot part stalks under 4 cm apart,
  :mod:`pipeline.stalks.slices` says why); two lines that fit the same cylinder (the two
  sides of one stalk) are merged by their fitted axes (``dedupe_fitted_m``);
- short stretches (issue 16): the centroids no line took are searched again from bases in any
  slice for lines of ``short_min_inliers`` (2) or more
  (:func:`~pipeline.stalks.lines.short_stalk_lines`): a stalk hidden but for a 10-25 cm
  window. Such a line is checked over its own stretch only, and must pass a strong cylinder
  check (``CylinderCheckParams.short_*``: half its points on the surface, a stalk's radius,
  near vertical) and not cut into a stalk already found.

What the training misses are: stalks seen over less than 0.3 m of their height (the rest
hidden by leaves or neighbours, or out of view), lines the cylinder check rejects (mostly in
clumps: the leaves and neighbours within its 2.5 cm lower the fraction of points on the
surface), and clumps of stalks under 4 cm apart whose histogram regions merge or whose
centroids a line through two crossing stalks took. The clump split and the short lines' search
(issue 16) recover many of the last two kinds; the stalks they still miss are nearly all seen
over one or two slices (fewer than 2 centroids, or too few points for the strong check). Their
cost is paid back by faster shared stages (the voxel grid, region statistics, the cylinder
check's index, the best-first search's bookkeeping). Scores per twin variant and stage times:
``stalkbot bench stalks`` (recorded in BENCHMARKS.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.cloud import PointCloud
from pipeline.cylinder.fit import Cylinder
from pipeline.frontend.filters import voxel_downsample
from pipeline.frontend.normals import estimate_normals
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, Stalk
from pipeline.stalks.fit import CloudIndex, fit_stalk_cylinder
from pipeline.stalks.level import level_transform
from pipeline.stalks.lines import (
    StalkLine,
    dedupe_lines,
    dedupe_stalks,
    find_stalk_lines,
    short_stalk_lines,
)
from pipeline.stalks.params import (
    StalkParams,
)
from pipeline.stalks.slices import SliceResult, slice_histograms


def slice_centroids(
    cloud: PointCloud, slices: list[SliceResult], region_height: bool
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """All slices' centroids stacked (K, 3) and their slice numbers (K,)."""
    cents, idx = [], []
    for sl in slices:
        cc = sl.centroids.copy()
        if region_height and sl.n_regions:
            reg = sl.point_region
            z = cloud.xyz[sl.point_index, 2]
            cnt = np.bincount(reg, minlength=sl.n_regions + 1)[1:]
            zs = np.bincount(reg, weights=z, minlength=sl.n_regions + 1)[1:]
            cc[:, 2] = np.where(cnt > 0, zs / np.maximum(cnt, 1), cc[:, 2])
        cents.append(cc)
        idx.append(np.full(len(cc), sl.index, dtype=np.int64))
    if not cents:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    return np.concatenate(cents), np.concatenate(idx)


@dataclass
class StalkExtraction:
    """Everything :func:`extract_stalks` computed, in the levelled frame."""

    stalks: list[Stalk]
    lines: list[StalkLine]
    slices: list[SliceResult]
    centroids: NDArray[np.float64]
    centroid_slice: NDArray[np.int64]
    timings_s: dict[str, float] = field(default_factory=dict)


def extract_stalks(
    cloud: PointCloud,
    params: StalkParams | None = None,
    *,
    cancel: CancelToken | None = None,
) -> StalkExtraction:
    """Stalks of a levelled cloud with normals (ground z = 0, +z up), in that frame."""
    p = params or StalkParams()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    slices = slice_histograms(cloud, p.slices)
    cents, sidx = slice_centroids(cloud, slices, p.region_height)
    timings["slices"] = time.perf_counter() - t0
    check(cancel)
    t0 = time.perf_counter()
    lines = find_stalk_lines(cents, sidx, p)
    short: list[StalkLine] = []
    if 0 < p.short_min_inliers < p.min_inliers and p.cylinder is not None:
        short = short_stalk_lines(cents, sidx, lines, p)
        lines = lines + short
    top_z = p.slices.slice_bounds(p.slices.n_slices - 1)[1]
    heights = (p.slices.base_z_m + 0.25 * top_z, p.slices.base_z_m + 0.75 * top_z)
    lines = dedupe_lines(lines, p.dedupe_m, heights)
    timings["lines"] = time.perf_counter() - t0
    check(cancel)
    t0 = time.perf_counter()
    stalks: list[Stalk] = []
    ends = [
        (line.at_height(p.slices.base_z_m), line.at_height(float(cents[line.inliers[-1], 2])))
        for line in lines
    ]
    short_ids = {id(q) for q in short}
    index = None
    if p.cylinder is not None and lines:
        index = CloudIndex(cloud, np.array(ends), p.cylinder.search_m)
    for line, (base, top) in zip(lines, ends, strict=True):
        radius = None
        if index is not None:
            strong = id(line) in short_ids
            lo, hi = base, top
            if strong:
                # Leftovers beside a found stalk (its far side, a split-off part) need no fit.
                z_mid = float(cents[line.inliers, 2].mean())
                if _overlaps(line.at_height(z_mid)[:2], p.cylinder.short_min_radius_m, z_mid,
                             stalks):  # fmt: skip
                    continue
                # A short stalk is checked only over the stretch its centroids cover.
                half = 0.5 * p.slices.thickness_m
                lo = line.at_height(float(cents[line.inliers[0], 2]) - half)
                hi = line.at_height(float(cents[line.inliers[-1], 2]) + half)
            fit = fit_stalk_cylinder(index, lo, hi, p.cylinder, strong=strong)
            if fit is None:
                continue
            radius = fit.radius_m
            if strong:
                z_mid = float(cents[line.inliers, 2].mean())
                if _overlaps(_on_axis(fit.cylinder, z_mid)[:2], radius, z_mid, stalks):
                    continue
            if p.report_axis:
                # The centroids lie on the visible surface, a radius in front of the axis.
                base, top = _on_axis(fit.cylinder, base[2]), _on_axis(fit.cylinder, top[2])
        stalks.append(
            Stalk(base=_vec(base), top=_vec(top), radius=radius, score=float(len(line.inliers)))
        )
    if p.dedupe_fitted_m > 0:
        stalks = dedupe_stalks(stalks, p.dedupe_fitted_m, heights)
    timings["cylinder"] = time.perf_counter() - t0
    return StalkExtraction(stalks, lines, slices, cents, sidx, timings)


def _overlaps(xy: NDArray[np.float64], radius: float, z: float, stalks: list[Stalk]) -> bool:
    """Whether a stalk of ``radius`` with its axis at ``xy`` at height ``z`` cuts into one of
    ``stalks``: a short stalk made of the centroids a found stalk left beside it (two stalks'
    axes are at least their radii apart)."""
    if not stalks:
        return False
    b = np.array([s.base for s in stalks])
    t = np.array([s.top for s in stalks])
    r = np.array([s.radius or 0.0 for s in stalks])
    at = b[:, :2] + ((z - b[:, 2]) / (t[:, 2] - b[:, 2]))[:, None] * (t[:, :2] - b[:, :2])
    gap = np.linalg.norm(at - xy, axis=1)
    return bool((gap < radius + r).any())


def _on_axis(cyl: Cylinder, z: float) -> NDArray[np.float64]:
    """The point of the cylinder's axis at height ``z`` (the axis is near vertical)."""
    return cyl.center + (z - cyl.center[2]) / cyl.axis[2] * cyl.axis


def _vec(v: NDArray[np.float64]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def detect_stalks(
    cloud: PointCloud,
    params: StalkParams | None = None,
    *,
    up: ArrayLike | None = None,
    levelled: bool = False,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> DetectionResult:
    """Pipeline B on a stitched cloud in any frame; stalks come back in that frame.

    Unless ``levelled`` (the cloud already has ground z = 0, +z up), see
    :func:`pipeline.stalks.level.level_transform`
    for how the ground is found. Normals are (re)estimated on the levelled cloud.
    """
    p = params or StalkParams()
    timings: dict[str, float] = {}
    report(progress, 0.0, "levelling")
    t0 = time.perf_counter()
    if p.voxel_m > 0 and len(cloud):
        cloud = voxel_downsample(cloud, p.voxel_m)[0]
    timings["voxel"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    t_level = np.eye(4) if levelled else level_transform(cloud, p.ground, up=up)
    work = cloud.transformed(t_level)
    timings["level"] = time.perf_counter() - t0
    check(cancel)
    report(progress, 0.2, "normals")
    t0 = time.perf_counter()
    work = _with_normals(work, p)
    timings["normals"] = time.perf_counter() - t0
    check(cancel)
    report(progress, 0.6, "slices and lines")
    ext = extract_stalks(work, p, cancel=cancel)
    timings.update(ext.timings_s)
    back = np.linalg.inv(t_level)
    stalks = [_stalk_transformed(s, back) for s in ext.stalks]
    report(progress, 1.0, "done")
    return DetectionResult(
        pipeline="stalks",
        stalks=stalks,
        timings_s=timings,
        params=p.model_dump(mode="json"),
        reason=None if stalks else "no line through the slice centroids made a stalk",
    )


def _with_normals(cloud: PointCloud, p: StalkParams) -> PointCloud:
    """The part of the levelled cloud the slices cover, with fresh normals."""
    top = p.slices.slice_bounds(p.slices.n_slices - 1)[1]
    z = cloud.xyz[:, 2]
    # Normals need neighbours just outside the slices too; keep a margin of one patch.
    band = (z >= p.slices.base_z_m - p.normal_radius_m) & (z < top + p.normal_radius_m)
    return estimate_normals(cloud.select(band), radius_m=p.normal_radius_m, k=p.normal_max_nn)


def _stalk_transformed(s: Stalk, t: NDArray[np.float64]) -> Stalk:
    def m(v: tuple[float, float, float]) -> tuple[float, float, float]:
        return _vec(t[:3, :3] @ np.asarray(v) + t[:3, 3])

    return s.model_copy(update={"base": m(s.base), "top": m(s.top)})
