"""The mechanics of registering one frame onto another for :mod:`pipeline.frontend.stitch`:
filtering a frame for matching, coarse-to-fine point-to-plane ICP with a Tukey kernel measured
on the pair, residuals and robust fitness, and the FFT translation search used without
odometry. :class:`~pipeline.frontend.params.StitchParams` holds every setting and documents
the method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.arrays import column_max, column_min
from pipeline.cloud import PointCloud
from pipeline.frontend.filters import remove_statistical_outliers
from pipeline.frontend.params import IcpStage, StitchParams
from pipeline.o3d import open3d

F64 = NDArray[np.float64]
# Consistent estimate of a normal distribution's sigma from the median absolute deviation.
MAD_TO_SIGMA = 1.4826


def voxel_centroids(xyz: F64, voxel_m: float, weights: F64 | None = None) -> tuple[F64, F64]:
    """Centroid and point count (or summed ``weights``) of each occupied ``voxel_m`` cube."""
    if len(xyz) == 0:
        return np.empty((0, 3)), np.empty(0)
    cells = np.floor(xyz / voxel_m).astype(np.int64)
    cells -= column_min(cells)
    keys = np.ravel_multi_index(cells.T, column_max(cells) + 1)  # type: ignore[call-overload]
    _, inverse = np.unique(keys, return_inverse=True)
    w = np.ones(len(xyz)) if weights is None else weights
    mass = np.bincount(inverse, weights=w)
    cen = np.column_stack([np.bincount(inverse, weights=w * xyz[:, a]) for a in range(3)])
    return cen / mass[:, None], mass


def typical_count(mass: F64) -> float:
    """The count of the voxel a typical point lies in: the median over points, not voxels
    (on a stereo frame most voxels hold a lone stray point, most points lie on surfaces)."""
    order = np.sort(mass)
    return float(order[np.searchsorted(np.cumsum(order), 0.5 * order.sum())])


@dataclass
class PreparedFrame:
    """A frame filtered for matching: per stage, Open3D centroids with normals (as a target),
    and the same as arrays for the residual checks."""

    clouds: list[object]
    xyz: list[F64]
    normals: list[F64]

    def __len__(self) -> int:
        """Centroids at the coarsest stage (the fewest)."""
        return min(len(x) for x in self.xyz)


def prepare_frame(cloud: PointCloud, params: StitchParams) -> PreparedFrame:
    """``cloud`` filtered for matching and downsampled to every stage's voxel (see
    :class:`~pipeline.frontend.params.StitchParams`)."""
    o3d = open3d()
    z = cloud.xyz[:, 2]
    keep = (z >= params.min_depth_m) & (z <= params.max_depth_m)
    if params.dark_min_rgb is not None and cloud.rgb is not None:
        keep &= ~(cloud.rgb < np.asarray(params.dark_min_rgb, dtype=np.uint8)).all(axis=1)
    order = sorted(range(len(params.stages)), key=lambda s: params.stages[s].voxel_m)
    cen, mass = voxel_centroids(cloud.xyz[keep], params.stages[order[0]].voxel_m)
    if len(mass):
        dense = mass >= params.min_voxel_share * typical_count(mass)
        cen, mass = cen[dense], mass[dense]
    if params.sor_std_ratio is not None and len(cen) > params.sor_k:
        # On the centroids, not the points: the same strays go, from a tenth of the points or less.
        _, kept = remove_statistical_outliers(PointCloud(cen), params.sor_k, params.sor_std_ratio)
        cen, mass = cen[kept], mass[kept]
    out: list[object] = [None] * len(order)
    xyz: list[F64] = [np.empty((0, 3))] * len(order)
    normals: list[F64] = [np.empty((0, 3))] * len(order)
    for j, s in enumerate(order):
        stage = params.stages[s]
        if j > 0:
            # Each coarser grid from the finer centroids, weighted by the points they hold.
            cen, mass = voxel_centroids(cen, stage.voxel_m, mass)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cen))
        if len(cen):
            pcd.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(
                    radius=stage.voxel_m * params.normal_radius_factor,
                    max_nn=params.normal_max_nn,
                )
            )
        out[s], xyz[s], normals[s] = pcd, cen, np.asarray(pcd.normals).reshape(-1, 3)
    return PreparedFrame(out, xyz, normals)


def residuals_m(
    source: PreparedFrame, target: PreparedFrame, stage: int, t: F64, params: StitchParams
) -> F64:
    """Point-to-plane residuals at ``stage`` of the source centroids moved by ``t`` that have a
    target centroid within the stage's correspondence distance (Open3D's parallel search)."""
    o3d = open3d()
    res = o3d.pipelines.registration.evaluate_registration(
        source.clouds[stage],
        target.clouds[stage],
        params.stages[stage].max_correspondence_m,
        t,
    )
    return _correspondence_residuals(source, target, stage, t, res.correspondence_set)


def _correspondence_residuals(
    source: PreparedFrame, target: PreparedFrame, stage: int, t: F64, pairs: object
) -> F64:
    c = np.asarray(pairs)
    if len(c) == 0:
        return np.empty(0)
    p = np.einsum("ij,kj->ik", source.xyz[stage][c[:, 0]], t[:3, :3]) + t[:3, 3]
    d = p - target.xyz[stage][c[:, 1]]
    return np.einsum("ij,ij->i", d, target.normals[stage][c[:, 1]])


def kernel_m(residuals: F64, stage: IcpStage, params: StitchParams) -> tuple[float, float | None]:
    """(Tukey kernel, robust sigma of ``residuals``) for ``stage``: the stage's ``tukey_m`` or
    the measured one; with too few residuals to measure, the sigma is None and the kernel the
    stage's correspondence distance (unless fixed)."""
    sigma = None
    if len(residuals) >= params.min_points:
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(residuals)))
    if stage.tukey_m is not None:
        return stage.tukey_m, sigma
    if sigma is None:
        return stage.max_correspondence_m, None
    k = min(max(params.kernel_sigmas * sigma, params.min_kernel_m), stage.max_correspondence_m)
    return k, sigma


def register_pair(
    source: PreparedFrame, target: PreparedFrame, init: F64, params: StitchParams
) -> tuple[F64, F64]:
    """Coarse-to-fine point-to-plane ICP of ``source`` onto ``target`` from ``init``, each
    stage's Tukey kernel measured at the current estimate: T_target_source, and the
    point-to-plane residuals of the last stage's correspondences at it."""
    o3d = open3d()
    reg = o3d.pipelines.registration
    t = init.copy()
    r = np.empty(0)
    for s, stage in enumerate(params.stages):
        k, _ = kernel_m(residuals_m(source, target, s, t, params), stage, params)
        crit = reg.ICPConvergenceCriteria(
            relative_fitness=params.relative_fitness,
            relative_rmse=params.relative_rmse,
            max_iteration=stage.max_iterations,
        )
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=k))
        res = reg.registration_icp(
            source.clouds[s], target.clouds[s], stage.max_correspondence_m, t, est, crit
        )
        t = np.asarray(res.transformation, dtype=np.float64).copy()
        r = _correspondence_residuals(source, target, s, t, res.correspondence_set)
    return t, r


def robust_fitness(residuals: F64, points: int, inlier_m: float) -> tuple[float, float | None]:
    """(robust fitness, RMSE of the residuals within ``inlier_m`` or None if none are).

    The fitness is one minus the mean normalised Tukey loss with kernel ``inlier_m`` over all
    ``points`` source centroids (those without a correspondence count as lost): the share of
    inliers, each weighted by ``(1 - (r / inlier_m)^2)^3``. Unlike a plain inlier count, it
    drops when a pose moves the overlap by a fraction of the kernel.
    """
    u = np.clip(1.0 - (residuals / inlier_m) ** 2, 0.0, None)
    inl = u > 0.0
    rmse = float(np.sqrt(np.mean(residuals[inl] ** 2))) if inl.any() else None
    return float(np.sum(u**3)) / max(1, points), rmse


def search_translation(
    source: F64,
    target: F64,
    range_m: float,
    voxel_m: float,
    max_cells: int = 16_000_000,
) -> F64:
    """The shift (3,) within ``range_m`` per axis that best overlaps the occupancy grids of
    ``source + shift`` and ``target``, by FFT cross-correlation."""
    from scipy import fft

    lo = np.minimum(column_min(source), column_min(target)) - range_m
    hi = np.maximum(column_max(source), column_max(target)) + range_m
    # Coarsen the grid rather than exhaust memory on clouds with a far background.
    voxel = max(voxel_m, float(np.cbrt(np.prod(hi - lo) / max_cells)))
    dims = [fft.next_fast_len(int(np.ceil(e / voxel)) + 1, real=True) for e in hi - lo]

    def grid(x: F64) -> NDArray[np.float32]:
        g = np.zeros(dims, np.float32)
        i = np.floor((x - lo) / voxel).astype(np.intp)
        g[i[:, 0], i[:, 1], i[:, 2]] = 1.0
        return g

    corr = fft.irfftn(
        fft.rfftn(grid(target), workers=-1) * np.conj(fft.rfftn(grid(source), workers=-1)),
        s=dims,
        workers=-1,
    )
    r = int(range_m / voxel)
    axes = [np.r_[0 : r + 1, d - r : d] for d in dims]
    sub = corr[np.ix_(*axes)]
    best = np.unravel_index(int(np.argmax(sub)), sub.shape)
    cells = np.array([axes[a][best[a]] for a in range(3)])
    cells = np.where(cells > np.array(dims) // 2, cells - np.array(dims), cells)
    return cells * voxel
