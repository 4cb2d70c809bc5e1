"""Pipeline B: stalks from a stitched cloud (thesis chapter 6, Algorithm 2, Table 6.1).

Steps (:func:`detect_stalks`): level the cloud (ground z = 0, +z up; :mod:`pipeline.level`),
estimate normals, slice and histogram it (:mod:`pipeline.slices`), then search upward cones
from the region centroids of the two lowest slices and fit lines through the centroids
(:func:`find_stalk_lines`); stalks are reported in the input cloud's frame.

Line search as published (6.1.3): for each base centroid C in slices 0-1, the candidates S are
the centroids above C inside the cone of half-angle ``cone_angle_rad`` (0.2 rad) around the
vertical through C. For every c in S, the line C-c counts the centroids of S (and C) within
``inlier_m`` (0.025 m); the line with most inliers wins, ties to the smaller sum of squared
distances; a stalk needs at least ``min_inliers`` (4). Our reading of two points the thesis
leaves open: C counts as one of the inliers, and a centroid that already belongs to an accepted
stalk is not used again as a base (otherwise the slice-0 and slice-1 centroids of one stalk
would each report it).

Improvements (all off in :meth:`StalkParams.published`, on in :meth:`StalkParams.improved`,
the set the CLI uses by default):

- density-independent thresholds (``threshold_mode="density"`` in :mod:`pipeline.slices`);
- the line is refitted to its inlier centroids (least squares) instead of the first pair;
- centroids get the mean height of their region's points instead of the slice's mid height;
- near-duplicate stalks (axes within ``dedupe_m`` at two heights) are merged, keeping the one
  with more inliers;
- each stalk is checked and sized against the cloud with a cylinder fit
  (:func:`pipeline.stalk_fit.fit_stalk_cylinder`): a candidate whose nearby points do not
  wrap around a thin axis (a vertical leaf) is dropped, and the fitted radius is reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, Field

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.level import LevelParams, level_ground, rotation_between
from pipeline.normals import estimate_normals
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import DetectionResult, Stalk
from pipeline.slices import SliceParams, SliceResult, slice_histograms
from pipeline.stalk_fit import CloudIndex, CylinderCheckParams, fit_stalk_cylinder


class StalkParams(BaseModel):
    """Pipeline B parameters; defaults are thesis Table 6.1 (the published method)."""

    slices: SliceParams = Field(default_factory=SliceParams)
    base_slices: int = Field(default=2, ge=1, description="slices 0..base_slices-1 give bases")
    cone_angle_rad: float = Field(default=0.2, gt=0.0, lt=1.5, description="Table 6.1 theta")
    inlier_m: float = Field(default=0.025, gt=0.0, description="Table 6.1 rho, metres")
    min_inliers: int = Field(default=4, ge=2, description="Table 6.1 inliers_min")
    normal_radius_m: float = Field(default=0.02, gt=0.0, description="normal patch radius, m")
    normal_max_nn: int = Field(default=30, ge=3, description="neighbour cap for normals")
    normal_voxel_m: float = Field(
        default=0.0, ge=0.0, description="voxel size the cloud is thinned to first, m (0: none)"
    )
    refit_line: bool = Field(default=False, description="least-squares line through inliers")
    region_height: bool = Field(default=False, description="centroid z = region points' mean")
    dedupe_m: float = Field(default=0.0, ge=0.0, description="merge axes closer than this, m")
    cylinder: CylinderCheckParams | None = Field(
        default=None, description="cylinder confirmation and sizing (None: off)"
    )
    level: LevelParams = Field(default_factory=LevelParams)
    max_ground_tilt_rad: float = Field(
        default=0.6, gt=0.0, le=3.15, description="ground normal vs the given up, at most"
    )
    fallback_ground_percentile: float = Field(
        default=1.0, ge=0.0, le=50.0, description="no-ground fallback: this height is z = 0"
    )

    @staticmethod
    def published() -> StalkParams:
        """The thesis's method and values (Table 6.1), for comparison with its figures."""
        return StalkParams()

    @staticmethod
    def improved() -> StalkParams:
        """Our default: the published method plus the improvements in the module docstring."""
        return StalkParams(
            slices=SliceParams(threshold_mode="density"),
            normal_voxel_m=0.004,
            refit_line=True,
            region_height=True,
            dedupe_m=0.03,
            cylinder=CylinderCheckParams(),
        )


PARAMETER_SETS = {"published": StalkParams.published, "default": StalkParams.improved}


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


def find_stalk_lines(
    centroids: ArrayLike, slice_index: ArrayLike, params: StalkParams | None = None
) -> list[StalkLine]:
    """Cone search and line RANSAC over slice centroids (Algorithm 2 lines 14-21).

    ``centroids`` (K, 3) in the levelled frame, ``slice_index`` (K,) the slice of each.
    """
    p = params or StalkParams()
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(slice_index, dtype=np.int64).reshape(-1)
    used = np.zeros(len(c), dtype=bool)
    tan = np.tan(p.cone_angle_rad)
    lines: list[StalkLine] = []
    # Bases bottom-up so a stalk is found from its lowest centroid first.
    bases = np.flatnonzero(s < p.base_slices)
    bases = bases[np.lexsort((c[bases, 1], c[bases, 0], s[bases]))]
    for b in bases:
        if used[b]:
            continue
        rel = c - c[b]
        dz = rel[:, 2]
        in_cone = (dz > 1e-9) & (np.hypot(rel[:, 0], rel[:, 1]) < dz * tan) & ~used
        cand = np.flatnonzero(in_cone)
        if len(cand) + 1 < p.min_inliers:
            continue
        group = np.concatenate([[b], cand])
        dirs = rel[cand] / np.linalg.norm(rel[cand], axis=1, keepdims=True)
        dist = _line_distances(c[group], c[b], dirs)  # (candidates, group)
        inl = dist <= p.inlier_m
        count = inl.sum(axis=1)
        ssd = np.where(inl, dist**2, 0.0).sum(axis=1)
        best = int(np.lexsort((ssd, -count))[0])
        if count[best] < p.min_inliers:
            continue
        members = group[inl[best]]
        members = members[np.argsort(c[members, 2], kind="stable")]
        point, direction, best_ssd = c[b], dirs[best], float(ssd[best])
        if p.refit_line:
            point, direction = _fit_line(c[members])
            best_ssd = float((_line_distances(c[members], point, direction[None])[0] ** 2).sum())
        used[members] = True
        lines.append(StalkLine(point, direction, members, best_ssd))
    return lines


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
    index = CloudIndex(cloud) if p.cylinder is not None and lines else None
    for line in lines:
        base = line.at_height(p.slices.base_z_m)
        top = line.at_height(float(cents[line.inliers[-1], 2]))
        radius = None
        if index is not None:
            fit = fit_stalk_cylinder(index, base, top, p.cylinder)
            if fit is None:
                continue
            radius = fit.radius_m
        stalks.append(
            Stalk(base=_vec(base), top=_vec(top), radius=radius, score=float(len(line.inliers)))
        )
    timings["cylinder"] = time.perf_counter() - t0
    return StalkExtraction(stalks, lines, slices, cents, sidx, timings)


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

    Unless ``levelled`` (the cloud already has ground z = 0, +z up), see :func:`level_transform`
    for how the ground is found. Normals are (re)estimated on the levelled cloud.
    """
    p = params or StalkParams()
    timings: dict[str, float] = {}
    report(progress, 0.0, "levelling")
    t0 = time.perf_counter()
    t_level = np.eye(4) if levelled else level_transform(cloud, p, up=up)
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


def level_transform(
    cloud: PointCloud, params: StalkParams | None = None, *, up: ArrayLike | None = None
) -> NDArray[np.float64]:
    """T_level_input: the 4x4 transform putting the ground at z = 0 with +z up.

    The ground is the RANSAC plane of :func:`pipeline.level.level_ground` (brown points, camera
    at the origin above it). With ``up`` (the input's rough vertical) given, a plane more than
    ``max_ground_tilt_rad`` from it is not the ground (a wall of leaves). Fallback when no
    ground is found and ``up`` is given: ``up`` is the vertical and the height of the lowest
    points (the ``fallback_ground_percentile`` percentile) is z = 0. Without ``up`` that is an
    error asking for it.
    """
    p = params or StalkParams()
    u = None
    if up is not None:
        u = np.asarray(up, dtype=np.float64).reshape(3)
        if not np.linalg.norm(u) > 0:
            raise StalkbotError("the up vector must not be zero")
        u = u / np.linalg.norm(u)
    try:
        t = level_ground(cloud, p.level).transform_array()
        if u is None or np.arccos(np.clip(t[2, :3] @ u, -1, 1)) <= p.max_ground_tilt_rad:
            return t
    except StalkbotError as exc:
        if u is None:
            raise StalkbotError(
                f"{exc}; give the cloud's vertical (--up x,y,z) to use the lowest points as "
                "the ground instead"
            ) from exc
    t = np.eye(4)
    t[:3, :3] = rotation_between(u, [0.0, 0.0, 1.0])
    z = cloud.xyz @ t[2, :3]
    t[2, 3] = -float(np.percentile(z, p.fallback_ground_percentile)) if len(z) else 0.0
    return t


def _with_normals(cloud: PointCloud, p: StalkParams) -> PointCloud:
    """The part of the cloud the slices cover, thinned if asked, with fresh normals."""
    top = p.slices.slice_bounds(p.slices.n_slices - 1)[1]
    z = cloud.xyz[:, 2]
    # Normals need neighbours just outside the slices too; keep a margin of one patch.
    band = (z >= p.slices.base_z_m - p.normal_radius_m) & (z < top + p.normal_radius_m)
    work = cloud.select(band)
    if p.normal_voxel_m > 0 and len(work):
        pcd = work.to_open3d().voxel_down_sample(p.normal_voxel_m)
        work = PointCloud.from_open3d(pcd)
    return estimate_normals(work, radius_m=p.normal_radius_m, k=p.normal_max_nn)


def _stalk_transformed(s: Stalk, t: NDArray[np.float64]) -> Stalk:
    def m(v: tuple[float, float, float]) -> tuple[float, float, float]:
        return _vec(t[:3, :3] @ np.asarray(v) + t[:3, 3])

    return s.model_copy(update={"base": m(s.base), "top": m(s.top)})
