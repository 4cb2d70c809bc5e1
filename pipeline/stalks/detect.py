"""Pipeline B: stalks from a stitched cloud (thesis chapter 6, Algorithm 2, Table 6.1).

Steps (:func:`detect_stalks`): level the cloud (ground z = 0, +z up;
:mod:`pipeline.frontend.level`), estimate normals, slice and histogram it
(:mod:`pipeline.stalks.slices`), then search upward cones from the region centroids of the
lowest slices and fit lines through the centroids
(:func:`find_stalk_lines`); stalks are reported in the input cloud's frame.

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
  front of it: on training scenes the median offset to the true axis drops from 11 to 1 mm).

What the training misses are (twin flash seeds 0-19, improved set, 75 of 427 stalks): 30 seen
over less than 0.3 m of their height (the rest hidden by leaves or neighbours, or out of
view), 22 found as a line but rejected by the cylinder check (mostly stalks in clumps, whose
neighbours' points crowd the check's neighbourhood), 16 in clumps of stalks under 4 cm apart
(touching, at 2.5-3.5 cm diameters) whose histogram regions merge, 7 others.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, Field

from pipeline.cloud import PointCloud
from pipeline.cylinder.fit import Cylinder
from pipeline.frontend.filters import voxel_downsample
from pipeline.frontend.normals import estimate_normals
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, Stalk
from pipeline.stalks.fit import CloudIndex, CylinderCheckParams, fit_stalk_cylinder
from pipeline.stalks.level import GroundParams, level_transform
from pipeline.stalks.slices import SliceParams, SliceResult, slice_histograms


class StalkParams(BaseModel):
    """Pipeline B parameters; defaults are thesis Table 6.1 (the published method)."""

    slices: SliceParams = Field(default_factory=SliceParams)
    base_slices: int = Field(default=2, ge=1, description="slices 0..base_slices-1 give bases")
    cone_angle_rad: float = Field(default=0.2, gt=0.0, lt=1.5, description="Table 6.1 theta")
    inlier_m: float = Field(default=0.025, gt=0.0, description="Table 6.1 rho, metres")
    min_inliers: int = Field(default=4, ge=2, description="Table 6.1 inliers_min")
    normal_radius_m: float = Field(default=0.02, gt=0.0, description="normal patch radius, m")
    normal_max_nn: int = Field(default=12, ge=3, description="neighbour cap for normals")
    voxel_m: float = Field(
        default=0.0, ge=0.0, description="voxel size the cloud is thinned to first, m (0: none)"
    )
    refit_line: bool = Field(default=False, description="least-squares line through inliers")
    one_per_slice: bool = Field(default=False, description="a line takes one centroid a slice")
    best_first: bool = Field(
        default=False, description="accept the best line over all bases first (not bottom-up)"
    )
    msac: bool = Field(default=False, description="score lines by sum of 1 - (d/rho)^2")
    refit_inlier_m: float = Field(
        default=0.0, ge=0.0, description="trim the refit to centroids this near, m (0: off)"
    )
    region_height: bool = Field(default=False, description="centroid z = region points' mean")
    dedupe_m: float = Field(default=0.0, ge=0.0, description="merge axes closer than this, m")
    cylinder: CylinderCheckParams | None = Field(
        default=None, description="cylinder confirmation and sizing (None: off)"
    )
    report_axis: bool = Field(
        default=False, description="report the fitted cylinder's axis, not the centroid line"
    )
    ground: GroundParams = Field(default_factory=GroundParams)

    @staticmethod
    def thesis() -> StalkParams:
        """Table 6.1 literally: alpha = 40 and beta = 80 points, whatever the cloud's density."""
        return StalkParams()

    @staticmethod
    def published() -> StalkParams:
        """The published method with alpha and beta carried over to the cloud's size.

        As chapter 7 does (alpha = N / noise_factor, beta = N / hotspot_factor), with factors
        that give Table 6.1's 40 and 80 for a chapter-6 stitched cloud: about 500,000 points
        (chapter 7 calls its 1 M point S7 clouds "approximately twice as large"). The cloud is
        first thinned to 4 mm voxels, as the default set does (the thesis thinned its images
        4x instead); on the twin's 5-frame clouds that leaves about the thesis's 500,000.
        """
        n_thesis = 500_000
        return StalkParams(
            slices=SliceParams(
                threshold_mode="cloud_size",
                noise_factor=n_thesis / 40,
                hotspot_factor=n_thesis / 80,
            ),
            voxel_m=0.004,
        )

    @staticmethod
    def improved() -> StalkParams:
        """Our default: the published method plus the improvements in the module docstring.

        Tuned on twin flash seeds 0-19 only (held out: 100 on, which ``bench stalks`` reports),
        checked on twin variants (lower resolution, crowded and leafy, weedy and dim).
        """
        return StalkParams(
            slices=SliceParams(
                threshold_mode="density",
                alpha_strips=0.15,
                beta_strips=0.3,
                split_distance_m=0.02,
                centroid="peak",
                step_m=0.05,
                thickness_m=0.1,
                n_slices=16,
            ),
            base_slices=8,
            min_inliers=5,
            voxel_m=0.004,
            msac=True,
            best_first=True,
            refit_line=True,
            refit_inlier_m=0.01,
            region_height=True,
            dedupe_m=0.015,
            cylinder=CylinderCheckParams(),
            report_axis=True,
        )


PARAMETER_SETS = {
    "thesis": StalkParams.thesis,
    "published": StalkParams.published,
    "default": StalkParams.improved,
}
"""Named parameter sets (the CLI's ``--set``)."""
DEFAULT_SET = "default"
"""The set the command line, the server and the benchmark run unless told otherwise."""


@dataclass(frozen=True, eq=False)
class StalkLine:
    """A line through slice centroids, in the levelled frame (metres).

    Attributes:
        point: a point on the line (the base centroid, or the inliers' mean when refitted).
        direction: unit direction, pointing up.
        inliers: indices of the inlier centroids, lowest first.
        ssd: sum of squared inlier distances to the line, m^2.
    """

    point: NDArray[np.float64]
    direction: NDArray[np.float64]
    inliers: NDArray[np.int64]
    ssd: float

    def at_height(self, z: float) -> NDArray[np.float64]:
        """The point of the line at height ``z``."""
        return self.point + (z - self.point[2]) / self.direction[2] * self.direction


def _line_distances(
    points: NDArray[np.float64], origin: NDArray[np.float64], directions: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(L, P) distances of ``points`` to the lines through ``origin`` along unit ``directions``."""
    rel = points - origin
    along = directions @ rel.T
    sq = (rel * rel).sum(axis=1)[None, :] - along**2
    return np.sqrt(np.maximum(sq, 0.0))


def _fit_line(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares line (mean, unit upward direction) through ``points``."""
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    d = vt[0]
    return mean, d if d[2] >= 0 else -d


def _refit(
    c: NDArray[np.float64], members: NDArray[np.int64], p: StalkParams
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Least-squares line through ``members``; with ``refit_inlier_m`` > 0, twice more through
    only the members that close to the last fit (a leaf's or a neighbour's centroid within
    ``inlier_m`` tilts the line; dropped, it stays free for another stalk)."""
    point, direction = _fit_line(c[members])
    if p.refit_inlier_m <= 0:
        return point, direction, members
    for _ in range(2):
        d = _line_distances(c[members], point, direction[None])[0]
        keep = members[d <= p.refit_inlier_m]
        if len(keep) < 3 or len(keep) == len(members):
            break
        members = keep
        point, direction = _fit_line(c[members])
    return point, direction, members


def _closest_per_slice(
    dist: NDArray[np.float64], inl: NDArray[np.bool_], slice_of: NDArray[np.int64]
) -> NDArray[np.bool_]:
    """``inl`` keeping, per line (row) and slice, only the inlier closest to the line."""
    big = np.where(inl, dist, np.inf)
    keep = np.zeros_like(inl)
    rows = np.arange(len(big))
    for sl in np.unique(slice_of):
        cols = np.flatnonzero(slice_of == sl)
        j = cols[np.argmin(big[:, cols], axis=1)]
        keep[rows, j] = np.isfinite(big[rows, j])
    return keep


@dataclass(frozen=True, eq=False)
class _Candidate:
    """The best line from one base centroid and the centroids it looked at (its cone)."""

    line: StalkLine | None
    score: float
    looked_at: NDArray[np.int64]


def _line_from_base(
    b: int, c: NDArray[np.float64], s: NDArray[np.int64], used: NDArray[np.bool_], p: StalkParams
) -> _Candidate:
    """Cone search and line RANSAC from base centroid ``b`` over the unused centroids."""
    rel = c - c[b]
    dz = rel[:, 2]
    in_cone = (dz > 1e-9) & (np.hypot(rel[:, 0], rel[:, 1]) < dz * np.tan(p.cone_angle_rad))
    cand = np.flatnonzero(in_cone & ~used)
    looked_at = np.concatenate([[b], cand])
    if len(cand) + 1 < p.min_inliers:
        return _Candidate(None, 0.0, looked_at)
    group = looked_at
    dirs = rel[cand] / np.linalg.norm(rel[cand], axis=1, keepdims=True)
    dist = _line_distances(c[group], c[b], dirs)  # (candidates, group)
    inl = dist <= p.inlier_m
    if p.one_per_slice:
        inl = _closest_per_slice(dist, inl, s[group])
    count = inl.sum(axis=1)
    ssd = np.where(inl, dist**2, 0.0).sum(axis=1)
    if p.msac:
        # Each inlier scores 1 - (d / rho)^2: a line through the centres beats one that
        # merely passes within rho of as many of them.
        best = int(np.argmax(count - ssd / p.inlier_m**2))
    else:
        best = int(np.lexsort((ssd, -count))[0])
    if count[best] < p.min_inliers:
        return _Candidate(None, 0.0, looked_at)
    members = group[inl[best]]
    members = members[np.argsort(c[members, 2], kind="stable")]
    point, direction, best_ssd = c[b], dirs[best], float(ssd[best])
    if p.refit_line:
        point, direction, members = _refit(c, members, p)
        if len(members) < p.min_inliers:
            return _Candidate(None, 0.0, looked_at)
        best_ssd = float((_line_distances(c[members], point, direction[None])[0] ** 2).sum())
    line = StalkLine(point, direction, members, best_ssd)
    return _Candidate(line, len(members) - best_ssd / p.inlier_m**2, looked_at)


def find_stalk_lines(
    centroids: ArrayLike, slice_index: ArrayLike, params: StalkParams | None = None
) -> list[StalkLine]:
    """Cone search and line RANSAC over slice centroids (Algorithm 2 lines 14-21).

    ``centroids`` (K, 3) in the levelled frame, ``slice_index`` (K,) the slice of each.
    As published, bases are taken bottom-up and each keeps its best line. With
    ``best_first``, every base's best line is found and the best of all is accepted first
    (most inliers, MSAC-scored), the bases whose cones lost centroids to it are searched again,
    and so on: in a clump of stalks a line from the first base reached can borrow the upper
    centroids of a neighbour and leave that neighbour too few.
    """
    p = params or StalkParams()
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(slice_index, dtype=np.int64).reshape(-1)
    used = np.zeros(len(c), dtype=bool)
    lines: list[StalkLine] = []
    # Bases bottom-up so a stalk is found from its lowest centroid first.
    bases = np.flatnonzero(s < p.base_slices)
    bases = bases[np.lexsort((c[bases, 1], c[bases, 0], s[bases]))]
    if not p.best_first:
        for b in bases:
            if used[b]:
                continue
            line = _line_from_base(int(b), c, s, used, p).line
            if line is not None:
                used[line.inliers] = True
                lines.append(line)
        return lines
    cands = {int(b): _line_from_base(int(b), c, s, used, p) for b in bases}
    while True:
        live = [(k, v) for k, v in cands.items() if v.line is not None and not used[k]]
        if not live:
            return lines
        # Highest score; ties to the lower (earlier) base, as in the bottom-up order.
        b, best = max(live, key=lambda kv: kv[1].score)
        assert best.line is not None
        taken = best.line.inliers
        used[taken] = True
        lines.append(best.line)
        del cands[b]
        for k in list(cands):
            if used[k]:
                del cands[k]
            elif used[cands[k].looked_at].any():
                cands[k] = _line_from_base(k, c, s, used, p)


def dedupe_lines(
    lines: list[StalkLine], distance_m: float, heights: tuple[float, float]
) -> list[StalkLine]:
    """Drop lines within ``distance_m`` of a line with more inliers at both ``heights``."""
    if distance_m <= 0 or len(lines) < 2:
        return list(lines)
    order = sorted(range(len(lines)), key=lambda i: (-len(lines[i].inliers), lines[i].ssd))
    at = np.array([[lines[i].at_height(h)[:2] for h in heights] for i in order])  # (L, 2, 2)
    kept: list[int] = []
    for k in range(len(order)):
        if kept:
            gap = np.linalg.norm(at[kept] - at[k], axis=2).max(axis=1)
            if (gap < distance_m).any():
                continue
        kept.append(k)
    return [lines[order[k]] for k in kept]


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
    index = None
    if p.cylinder is not None and lines:
        index = CloudIndex(cloud, np.array(ends), p.cylinder.search_m)
    for line, (base, top) in zip(lines, ends, strict=True):
        radius = None
        if index is not None:
            fit = fit_stalk_cylinder(index, base, top, p.cylinder)
            if fit is None:
                continue
            radius = fit.radius_m
            if p.report_axis:
                # The centroids lie on the visible surface, a radius in front of the axis.
                base, top = _on_axis(fit.cylinder, base[2]), _on_axis(fit.cylinder, top[2])
        stalks.append(
            Stalk(base=_vec(base), top=_vec(top), radius=radius, score=float(len(line.inliers)))
        )
    timings["cylinder"] = time.perf_counter() - t0
    return StalkExtraction(stalks, lines, slices, cents, sidx, timings)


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
