"""Point cloud filters of the front end (thesis 5.2, 6.1.2, 7.3), vectorised.

Every filter returns ``(cloud, kept)`` where ``kept`` is an ``intp`` array of the indices of the
input points that were kept (in increasing order), so a caller can carry per-point data along.
All filters accept empty and one-point clouds. :class:`FilterParams` holds the thesis's values;
the functions' defaults are the same numbers.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline.arrays import column_max, column_min, group_heads
from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError

__all__ = [
    "FilterParams",
    "color_threshold",
    "crop_cylinder",
    "crop_sphere",
    "pass_through",
    "remove_dark",
    "remove_statistical_outliers",
    "voxel_downsample",
]

Rgb = tuple[int, int, int]


class FilterParams(BaseModel):
    """Front-end filter settings.

    Defaults: dark pixels are RGB all below (15, 15, 15) (thesis 6.1.2); statistical outlier
    removal drops points whose mean distance to their K neighbours is more than 1 standard
    deviation above the mean (6.1.2; the thesis does not state K: on twin flash frames K = 10
    removes 74 % of the injected outliers and keeps 94 % of the rest, slightly better than 20
    or 50 and cheapest); 3 cm voxels (6.1.2); stalk colour threshold
    RGB >= (70, 80, 40) (Table 7.1); 10 mm normal radius (Table 7.1).
    """

    model_config = ConfigDict(extra="forbid")

    dark_min_rgb: Rgb = (15, 15, 15)
    sor_k: int = Field(10, ge=1, le=1000)
    sor_std_ratio: float = Field(1.0, gt=0.0)
    voxel_m: float = Field(0.03, gt=0.0)
    color_min_rgb: Rgb = (70, 80, 40)
    normal_radius_m: float = Field(0.01, gt=0.0)

    @field_validator("dark_min_rgb", "color_min_rgb")
    @classmethod
    def _rgb_range(cls, v: Rgb) -> Rgb:
        if any(not 0 <= c <= 255 for c in v):
            raise ValueError(f"RGB values must be in 0..255, got {v}")
        return v


def _kept(mask: NDArray[np.bool_]) -> NDArray[np.intp]:
    return np.flatnonzero(mask).astype(np.intp)


def _result(cloud: PointCloud, kept: NDArray[np.intp]) -> tuple[PointCloud, NDArray[np.intp]]:
    return cloud.select(kept), kept


def _rgb_or_fail(cloud: PointCloud, what: str) -> NDArray[np.uint8]:
    if cloud.rgb is None:
        raise StalkbotError(f"{what} needs a coloured cloud, but this cloud has no rgb")
    return cloud.rgb


def _rgb_vector(v: ArrayLike, name: str) -> NDArray[np.int64]:
    a = np.asarray(v, dtype=np.int64).reshape(-1)
    if a.shape != (3,):
        raise StalkbotError(f"{name} must be three RGB values, got {v!r}")
    return a


def remove_dark(
    cloud: PointCloud, min_rgb: ArrayLike = (15, 15, 15)
) -> tuple[PointCloud, NDArray[np.intp]]:
    """Drop points whose channels are ALL below ``min_rgb`` (thesis 6.1.2: background and bad
    correspondences are dark under flash lighting)."""
    rgb = _rgb_or_fail(cloud, "remove_dark")
    dark = (rgb.astype(np.int64) < _rgb_vector(min_rgb, "min_rgb")).all(axis=1)
    return _result(cloud, _kept(~dark))


def color_threshold(
    cloud: PointCloud, min_rgb: ArrayLike = (70, 80, 40), max_rgb: ArrayLike | None = None
) -> tuple[PointCloud, NDArray[np.intp]]:
    """Keep points with every channel >= ``min_rgb`` (and <= ``max_rgb`` if given); Table 7.1."""
    rgb = _rgb_or_fail(cloud, "color_threshold").astype(np.int64)
    keep = (rgb >= _rgb_vector(min_rgb, "min_rgb")).all(axis=1)
    if max_rgb is not None:
        hi = _rgb_vector(max_rgb, "max_rgb")
        if (hi < _rgb_vector(min_rgb, "min_rgb")).any():
            raise StalkbotError(f"max_rgb {tuple(hi)} is below min_rgb {tuple(min_rgb)}")  # type: ignore[arg-type]
        keep &= (rgb <= hi).all(axis=1)
    return _result(cloud, _kept(keep))


def _unit(v: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not np.isfinite(n) or n == 0.0:
        raise StalkbotError(f"{name} must be a non-zero 3-vector, got {v!r}")
    return a / n


def pass_through(
    cloud: PointCloud, axis: int | ArrayLike, lo: float, hi: float
) -> tuple[PointCloud, NDArray[np.intp]]:
    """Keep points with ``lo <= coordinate <= hi`` along ``axis`` (0/1/2 or a direction)."""
    if lo > hi:
        raise StalkbotError(f"pass-through limits must have lo <= hi, got {lo} > {hi}")
    if isinstance(axis, int | np.integer):
        if not 0 <= int(axis) <= 2:
            raise StalkbotError(f"pass-through axis must be 0, 1 or 2, got {axis}")
        coord = cloud.xyz[:, int(axis)]
    else:
        coord = np.einsum("ij,j->i", cloud.xyz, _unit(axis, "pass-through axis"))
    return _result(cloud, _kept((coord >= lo) & (coord <= hi)))


def crop_sphere(
    cloud: PointCloud, center: ArrayLike, radius_m: float
) -> tuple[PointCloud, NDArray[np.intp]]:
    """Keep points within ``radius_m`` of ``center`` (the arm's reach, thesis 7.3)."""
    if radius_m <= 0:
        raise StalkbotError(f"crop radius must be positive, got {radius_m}")
    d2 = ((cloud.xyz - np.asarray(center, dtype=np.float64).reshape(1, 3)) ** 2).sum(axis=1)
    return _result(cloud, _kept(d2 <= radius_m * radius_m))


def crop_cylinder(
    cloud: PointCloud,
    center: ArrayLike,
    axis: ArrayLike,
    radius_m: float,
    z_lo: float,
    z_hi: float,
) -> tuple[PointCloud, NDArray[np.intp]]:
    """Keep points within ``radius_m`` of the line through ``center`` along ``axis`` whose
    height along ``axis`` (measured from ``center``) is in ``[z_lo, z_hi]``."""
    if radius_m <= 0:
        raise StalkbotError(f"crop radius must be positive, got {radius_m}")
    if z_lo > z_hi:
        raise StalkbotError(f"cylinder limits must have z_lo <= z_hi, got {z_lo} > {z_hi}")
    u = _unit(axis, "cylinder axis")
    rel = cloud.xyz - np.asarray(center, dtype=np.float64).reshape(1, 3)
    h = np.einsum("ij,j->i", rel, u)
    r2 = (rel * rel).sum(axis=1) - h * h
    keep = (h >= z_lo) & (h <= z_hi) & (r2 <= radius_m * radius_m)
    return _result(cloud, _kept(keep))


def remove_statistical_outliers(
    cloud: PointCloud, k: int = 10, std_ratio: float = 1.0
) -> tuple[PointCloud, NDArray[np.intp]]:
    """PCL-style statistical outlier removal (thesis 6.1.2).

    For each point the mean distance to its ``k`` nearest neighbours; points whose mean is more
    than ``std_ratio`` standard deviations above the mean of all means are dropped. Clouds with
    at most ``k`` points use all the other points as neighbours. A point whose ``k`` neighbours
    all coincide with it is dropped too (as Open3D does: a duplicated cluster is not a surface).

    The neighbours come from pykdtree's OpenMP k-d tree in float32 about the centroid: on a
    300k-point twin frame it keeps exactly the points Open3D's ``remove_statistical_outlier``
    keeps, in less time.
    """
    if k < 1:
        raise StalkbotError(f"outlier removal needs k >= 1, got {k}")
    if std_ratio <= 0:
        raise StalkbotError(f"outlier removal needs std_ratio > 0, got {std_ratio}")
    n = len(cloud)
    if n <= 2:
        return _result(cloud, np.arange(n, dtype=np.intp))
    from pykdtree.kdtree import KDTree

    xyz = cloud.xyz
    local = np.ascontiguousarray(xyz - xyz.mean(axis=0), dtype=np.float32)
    dist, _ = KDTree(local).query(local, k=min(k, n - 1) + 1)
    # Column 0 is the point itself (distance 0), or a coincident twin: either way distance 0.
    mean = dist[:, 1:].mean(axis=1, dtype=np.float64)
    cut = mean.mean() + std_ratio * mean.std(ddof=1)
    return _result(cloud, np.flatnonzero((mean > 0) & (mean <= cut)).astype(np.intp))


def voxel_downsample(cloud: PointCloud, voxel_m: float) -> tuple[PointCloud, NDArray[np.intp]]:
    """One original point per ``voxel_m`` cube (the first in input order), thesis 6.1.2."""
    if not voxel_m > 0:
        raise StalkbotError(f"voxel size must be positive, got {voxel_m}")
    if len(cloud) == 0:
        return _result(cloud, np.empty(0, dtype=np.intp))
    q = cloud.xyz / voxel_m
    np.floor(q, out=q)
    lo = column_min(q)
    cells = (q - lo).astype(np.int64)
    dims = column_max(cells) + 1
    n_cells = float(np.prod(dims.astype(np.float64)))
    if n_cells < 2**62:
        keys = np.ravel_multi_index(cells.T, dims)  # type: ignore[call-overload]
        if n_cells < 2**32:
            keys = keys.astype(np.uint32)  # a quarter less to sort
        # The first point of each cube: a stable sort keeps input order within a key.
        first = group_heads(keys, np.argsort(keys, kind="stable"))
    else:  # a huge extent at a tiny voxel size: fall back to unique rows
        _, first = np.unique(cells, axis=0, return_index=True)
    return _result(cloud, np.sort(first).astype(np.intp))
