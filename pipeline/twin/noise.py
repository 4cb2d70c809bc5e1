"""The stereo noise model of the twin's truth-depth clouds.

A stereo matcher's disparity error is roughly constant in pixels, so depth error grows with the
square of depth: sigma_z = z^2 * sigma_d / (f * B) (f in pixels of the matched images, B the
baseline in metres, sigma_d the disparity error in pixels). Points move along their pixel's ray.
A small fraction of pixels become outliers with a disparity drawn uniformly over the matcher's
search range (wrong correspondences); they get label 0 (background) because they lie on no
surface.

Two further kinds of error that real stereo has are options, off by default (the default
model is unchanged, so datasets of the same seed stay identical): mismatched pixels whose
depth is off by a bounded factor (a correspondence found a few texels away on a similar
patch: depth -40 % to +50 % on real mast-camera frames), and sparse dark points far behind
the row where the truth has no surface (a matcher whose search range reaches past the row
finds the unlit background). Both are labelled background. :meth:`NoiseParams.real_stereo`
names the set measured on real mast-camera frames.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import PointCloud
from pipeline.twin import labels
from pipeline.twin.params import NoiseParams

F64 = NDArray[np.float64]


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
    and its per-point labels. Points outside ``range_m`` after noise are dropped (background
    points excepted, see :class:`NoiseParams`).
    """
    hit = np.isfinite(depth)
    v, u = np.nonzero(hit)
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
    # The optional errors draw only when enabled: the default model's random stream (and so
    # every default dataset) stays as it was.
    if params.mismatch_fraction > 0.0:
        mis = ~out & (rng.random(len(z)) < params.mismatch_fraction)
        z[mis] *= 1.0 + rng.uniform(*params.mismatch_depth_error, int(mis.sum()))
        lab[mis] = labels.BACKGROUND
    keep = (z >= range_m[0]) & (z <= range_m[1])
    u, v, z, lab = u[keep], v[keep], z[keep], lab[keep]
    if params.background_fraction > 0.0:
        bv, bu = np.nonzero(~hit)
        far = rng.random(len(bu)) < params.background_fraction
        bu, bv = bu[far], bv[far]
        u, v = np.concatenate([u, bu]), np.concatenate([v, bv])
        z = np.concatenate([z, rng.uniform(*params.background_depth_m, len(bu))])
        lab = np.concatenate([lab, np.full(len(bu), labels.BACKGROUND, np.int32)])
    xyz = np.column_stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    rgb = colour[v, u]
    if rgb.ndim == 1:
        rgb = np.repeat(rgb[:, None], 3, axis=1)
    return PointCloud(xyz, rgb), lab
