"""The twin's optional real-stereo errors (mismatched pixels, far dark background points, tilt
drift of the odometry) do what they say, and leave the default model exactly as it was."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.cloud import PointCloud
from pipeline.twin import labels
from pipeline.twin.cameras import PROFILES
from pipeline.twin.noise import depth_sigma_m, noisy_cloud
from pipeline.twin.params import MotionParams, NoiseParams, OdometryParams
from pipeline.twin.poses import odometry, trajectory
from pipeline.twin.specs import Ground

K = np.array([[300.0, 0, 49.5], [0, 300.0, 39.5], [0, 0, 1]])
BASELINE_M = 0.07


def old_noisy_cloud(depth, label_image, colour, K, baseline_m, range_m, params, rng):
    """The noise model as it was before the options: the reference for the defaults."""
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


def frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An 80 x 100 depth map (0.3-1.2 m, a third of it without a surface), labels, colour."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 1.2, (80, 100)).astype(np.float32)
    depth[:, :33] = np.nan
    lab = rng.choice([labels.GROUND, labels.LEAF, labels.stalk_label(3)], (80, 100))
    lab = lab.astype(np.int32)
    colour = rng.integers(0, 256, (80, 100, 3), dtype=np.uint8)
    colour[:, :33] = rng.integers(0, 12, (80, 33, 3), dtype=np.uint8)  # unlit background
    return depth, lab, colour


@pytest.mark.parametrize(
    "params",
    [NoiseParams(), NoiseParams(sigma_disparity_px=0.8, outlier_fraction=0.05)],
)
def test_defaults_reproduce_the_old_model_and_random_stream(params: NoiseParams) -> None:
    depth, lab, colour = frame()
    rng_new, rng_old = np.random.default_rng(5), np.random.default_rng(5)
    new, new_lab = noisy_cloud(depth, lab, colour, K, BASELINE_M, (0.05, 1.6), params, rng_new)
    old, old_lab = old_noisy_cloud(depth, lab, colour, K, BASELINE_M, (0.05, 1.6), params, rng_old)
    np.testing.assert_array_equal(new.xyz, old.xyz)
    np.testing.assert_array_equal(new.rgb, old.rgb)
    np.testing.assert_array_equal(new_lab, old_lab)
    # The next frame draws from the same stream: it must be where it was.
    assert rng_new.random() == rng_old.random()


def test_mismatched_pixels_share_and_depth_error_range() -> None:
    depth = np.full((200, 200), 0.5, np.float32)
    lab = np.full((200, 200), labels.LEAF, np.int32)
    params = NoiseParams(sigma_disparity_px=0.0, outlier_fraction=0.0, mismatch_fraction=0.1)
    cloud, out_lab = noisy_cloud(
        depth, lab, np.zeros((200, 200), np.uint8), K, BASELINE_M, (0.05, 3.0), params,
        np.random.default_rng(3),
    )  # fmt: skip
    moved = cloud.xyz[:, 2] != np.float64(np.float32(0.5))
    assert 0.09 < moved.mean() < 0.11
    np.testing.assert_array_equal(out_lab == labels.BACKGROUND, moved)
    error = cloud.xyz[moved, 2] / np.float64(np.float32(0.5)) - 1.0
    assert error.min() >= -0.40 and error.max() <= 0.50
    assert error.min() < -0.38 and error.max() > 0.48  # the whole range is drawn
    # Along the pixel's ray: x / z is unchanged.
    u = np.tile(np.arange(200), 200)
    assert np.allclose(cloud.xyz[:, 0] / cloud.xyz[:, 2], (u - K[0, 2]) / K[0, 0])


def test_background_points_are_far_dark_and_labelled_background() -> None:
    depth, lab, colour = frame(1)
    params = NoiseParams(outlier_fraction=0.0, background_fraction=0.2)
    # A range cut at 1.3 m: the background points lie beyond it and are kept all the same.
    cloud, out_lab = noisy_cloud(
        depth, lab, colour, K, BASELINE_M, (0.05, 1.3), params, np.random.default_rng(4)
    )
    far = cloud.xyz[:, 2] > 1.3
    n_empty = int(np.isnan(depth).sum())
    assert 0.17 * n_empty < far.sum() < 0.23 * n_empty
    assert cloud.xyz[far, 2].min() >= 1.4 and cloud.xyz[far, 2].max() <= 2.5
    assert np.all(out_lab[far] == labels.BACKGROUND)
    assert cloud.rgb is not None and cloud.rgb[far].max() < 12  # the unlit image's colour
    u = np.rint(cloud.xyz[far, 0] / cloud.xyz[far, 2] * K[0, 0] + K[0, 2]).astype(int)
    assert np.all(np.isnan(depth[:, u]))  # only where the truth had no surface


def test_real_stereo_preset_and_validation() -> None:
    p = NoiseParams.real_stereo()
    assert p.sigma_disparity_px == 0.35 and p.mismatch_fraction == 0.02
    assert p.mismatch_depth_error == (-0.40, 0.50) and p.background_depth_m == (1.4, 2.5)
    assert p.background_fraction > 0
    assert NoiseParams.model_validate_json(p.model_dump_json()) == p
    with pytest.raises(ValueError, match="mismatch_depth_error"):
        NoiseParams(mismatch_depth_error=(0.5, -0.4))
    with pytest.raises(ValueError, match="background_depth_m"):
        NoiseParams(background_depth_m=(2.5, 1.4))


def frame5_error(params: OdometryParams, seed: int) -> tuple[float, float]:
    """(m, deg) of the odometry's fifth s7 pose relative to its first, against the truth."""
    prof = PROFILES["s7"]
    rng = np.random.default_rng(seed)
    poses, planar = trajectory(prof, 5, 1.0, Ground(), MotionParams(), rng)
    odo = odometry(prof, planar, float(poses[0][2, 3]), params, rng)
    d = np.linalg.inv(np.linalg.inv(poses[0]) @ poses[-1]) @ (np.linalg.inv(odo[0]) @ odo[-1])
    return float(np.linalg.norm(d[:3, 3])), float(
        np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())
    )


def test_tilt_drift_off_by_default_and_rough_odometry_reaches_3_cm_and_1_5_deg() -> None:
    prof = PROFILES["s7"]
    rng = np.random.default_rng(0)
    poses, planar = trajectory(prof, 5, 1.0, Ground(), MotionParams(), rng)
    z = float(poses[0][2, 3])
    a, b = np.random.default_rng(1), np.random.default_rng(1)
    plain = odometry(prof, planar, z, OdometryParams(), a)
    explicit = odometry(prof, planar, z, OdometryParams(tilt_drift_sd_rad_per_m=0.0), b)
    np.testing.assert_array_equal(np.stack(plain), np.stack(explicit))
    assert a.random() == b.random()
    # Tilt drift turns the camera about the horizontal axes, not just about the vertical.
    tilted = odometry(prof, planar, z, OdometryParams(tilt_drift_sd_rad_per_m=0.2), rng)
    up = [t[:3, :3].T @ [0.0, 0.0, 1.0] for t in (plain[-1], tilted[-1])]
    assert np.degrees(np.arccos(np.clip(np.dot(*up), -1, 1))) > 0.1
    errors = np.array([frame5_error(OdometryParams.rough(), s) for s in range(60)])
    t90, r90 = np.percentile(errors[:, 0], 90), np.percentile(errors[:, 1], 90)
    assert 0.02 < t90 < 0.045 and 1.0 < r90 < 2.2
    default = np.array([frame5_error(OdometryParams(), s) for s in range(60)])
    assert np.percentile(default[:, 1], 90) < 0.6 * r90
