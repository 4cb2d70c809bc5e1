"""The stereo noise model of the twin's truth-depth clouds.

A stereo matcher's disparity error is roughly constant in pixels, so depth error grows with the
square of depth: sigma_z = z^2 * sigma_d / (f * B) (f in pixels of the matched images, B the
baseline in metres, sigma_d the disparity error in pixels). Points move along their pixel's ray.
A small fraction of pixels become outliers with a disparity drawn uniformly over the matcher's
search range (wrong correspondences); they get label 0 (background) because they lie on no
surface.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cloud import PointCloud
from pipeline.twin import labels

F64 = NDArray[np.float64]


class NoiseParams(BaseModel):
    """Disparity noise and outliers of the truth-depth clouds (sub-pixel SGBM is good to a few
    tenths of a pixel on textured surfaces)."""

    model_config = ConfigDict(extra="forbid")

    sigma_disparity_px: float = Field(0.3, ge=0.0, le=5.0)
    outlier_fraction: float = Field(0.005, ge=0.0, le=0.5)


def depth_sigma_m(z_m: F64 | float, focal_px: float, baseline_m: float, sigma_px: float) -> F64:
    """Standard deviation of stereo depth at depth ``z_m`` (metres)."""
    z = np.asarray(z_m, dtype=np.float64)
    return z * z * sigma_px / (focal_px * baseline_m)


def noisy_cloud(
    depth: NDArray[np.floating],
    label_image: NDArray[np.int32],
    colour: NDArray[np.uint8],
    K: F64,
    baseline_m: float,
    range_m: tuple[float, float],
    params: NoiseParams,
    rng: np.random.Generator,
) -> tuple[PointCloud, NDArray[np.int32]]:
    """The cloud of a truth ``depth`` map (NaN: no point) in the camera frame, with noise.

    ``colour`` is the left image at the depth map's resolution (RGB or grey). Returns the cloud
    and its per-point labels. Points outside ``range_m`` after noise are dropped.
    """
    v, u = np.nonzero(np.isfinite(depth))
    z = depth[v, u].astype(np.float64)
    lab = label_image[v, u].astype(np.int32)
    f = float(K[0, 0])
    z = z + rng.normal(0.0, 1.0, len(z)) * depth_sigma_m(
        z, f, baseline_m, params.sigma_disparity_px
    )
    out = rng.random(len(z)) < params.outlier_fraction
    d_lo, d_hi = f * baseline_m / range_m[1], f * baseline_m / range_m[0]
    z[out] = f * baseline_m / rng.uniform(d_lo, d_hi, int(out.sum()))
    lab[out] = labels.BACKGROUND
    keep = (z >= range_m[0]) & (z <= range_m[1])
    u, v, z, lab = u[keep], v[keep], z[keep], lab[keep]
    xyz = np.column_stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    rgb = colour[v, u]
    if rgb.ndim == 1:
        rgb = np.repeat(rgb[:, None], 3, axis=1)
    return PointCloud(xyz, rgb), lab
