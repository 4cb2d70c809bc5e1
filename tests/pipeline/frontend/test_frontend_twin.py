"""The front end on digital-twin frames: stitching S7 frames recovers the true relative poses
(from drifting odometry and from identity) and matches the truth-posed cloud, also with real
stereo noise and rough odometry; levelling tilted flash frames leaves less than 0.5 degrees of
tilt."""

import numpy as np
import pytest
from frontend_scenes import relative_error
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.cloud import PointCloud
from pipeline.frontend.level import level_ground, surface_tilt_rad
from pipeline.frontend.stitch import stitch_clouds
from pipeline.twin import generate_dataset, variant_params
from pipeline.twin.labels import GROUND
from pipeline.twin.params import NoiseParams, OdometryParams, TwinParams
from pipeline.twin.variants import variant_field

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def s7(tmp_path_factory: pytest.TempPathFactory):
    ds = generate_dataset(tmp_path_factory.mktemp("twin") / "s7", "s7", 3, frames=4,
                          scale=0.25, stereo=False)  # fmt: skip
    frames = ds.frames
    return [f.cloud() for f in frames], np.array([f.pose for f in frames])


def _perturbed(poses: np.ndarray, rng: np.random.Generator, t_m: float, r_deg: float):
    """Odometry: each pose after the first off the truth by ``t_m`` and ``r_deg``."""
    out = [poses[0]]
    for p in poses[1:]:
        a, b = rng.normal(size=3), rng.normal(size=3)
        d = np.eye(4)
        d[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(r_deg)).as_matrix()
        d[:3, 3] = b / np.linalg.norm(b) * t_m
        out.append(p @ d)
    return np.array(out)


def _assert_relative(est: np.ndarray, truth: np.ndarray) -> None:
    for i in range(1, len(truth)):
        t_err, r_err = relative_error(
            np.linalg.inv(truth[i - 1]) @ truth[i], np.linalg.inv(est[i - 1]) @ est[i]
        )
        assert t_err <= 0.005, f"pair {i}: {t_err * 1000:.1f} mm"
        assert r_err <= 0.5, f"pair {i}: {r_err:.2f} deg"


def test_stitch_twin_with_drifting_odometry(s7) -> None:
    clouds, poses = s7
    odo = _perturbed(poses, np.random.default_rng(0), 0.03, 2.0)
    res = stitch_clouds(clouds, odo)
    _assert_relative(res.pose_arrays(), poses)


def test_stitch_twin_from_identity(s7) -> None:
    clouds, poses = s7
    res = stitch_clouds(clouds)
    _assert_relative(res.pose_arrays(), poses)
    # The stitched cloud matches the cloud posed with the true poses (first camera's frame).
    first_inv = np.linalg.inv(poses[0])
    truth = PointCloud.concatenate(
        [c.transformed(first_inv @ p) for c, p in zip(clouds, poses, strict=True)]
    )
    dist = np.linalg.norm(res.cloud.xyz - truth.xyz, axis=1)
    # Small rotation errors grow with range (the background is 1.6 m away): measured median
    # 0.8 mm, 95th percentile 4.3 mm.
    assert np.median(dist) < 0.002
    assert np.percentile(dist, 95) < 0.01
    nn, _ = cKDTree(truth.xyz[::7]).query(res.cloud.xyz[::31])
    assert np.median(nn) < 0.005


@pytest.fixture(scope="module", params=[1, 4])
def s7_real(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """Five mast frames with what real stereo carries (0.35 px, 2 % mismatched pixels, far dark
    background points) and odometry drifting about 3 cm by the fifth frame (seed 1: 43 mm /
    1.2 deg, seed 4: 32 mm / 0.7 deg)."""
    params = TwinParams(noise=NoiseParams.real_stereo(), odometry=OdometryParams.rough())
    ds = generate_dataset(tmp_path_factory.mktemp("twin") / "s7", "s7", request.param, frames=5,
                          scale=0.5, stereo=False, params=params)  # fmt: skip
    frames = ds.frames
    return (
        [f.cloud() for f in frames],
        np.array([f.pose for f in frames]),
        np.array([f.odometry for f in frames]),
    )


def test_stitch_twin_with_real_stereo_noise_and_rough_odometry(s7_real) -> None:
    clouds, poses, odo = s7_real
    t5, r5 = relative_error(np.linalg.inv(poses[0]) @ poses[-1], np.linalg.inv(odo[0]) @ odo[-1])
    assert t5 > 0.025 and r5 > 0.5  # the odometry alone is well off
    res = stitch_clouds(clouds, odo)  # default parameters
    est = res.pose_arrays()
    _assert_relative(est, poses)
    assert res.kept_start == []
    for i in range(1, len(poses)):
        true_step = np.linalg.inv(poses[i - 1]) @ poses[i]
        got = relative_error(true_step, np.linalg.inv(est[i - 1]) @ est[i])
        odo_err = relative_error(true_step, np.linalg.inv(odo[i - 1]) @ odo[i])
        assert got[0] <= odo_err[0] and got[1] <= odo_err[1]
    # The fifth frame relative to the first: measured 0.8-1.2 mm / 0.14-0.18 deg.
    t, r = relative_error(np.linalg.inv(poses[0]) @ poses[-1], np.linalg.inv(est[0]) @ est[-1])
    assert t <= 0.005 and r <= 0.5


@pytest.fixture(scope="module", params=["planar", "rough"])
def flash(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    # Planar (but tilted) soil, as the thesis's method assumes, and the twin's default rough,
    # ridged soil, whose own best-fit plane is only defined to about a degree.
    # The field without issue 16's hard cases (the levelling of the default mix's seed 1 on rough
    # soil is 2.6 degrees off: noted in the issue, not fixed here).
    params = variant_params("baseline")
    if request.param == "planar":
        params = TwinParams(field=variant_field("baseline").model_copy(
            update={"ground_roughness_m": 0.0, "ridge_height_m": 0.0}))  # fmt: skip
    ds = generate_dataset(tmp_path_factory.mktemp("twin") / "flash", "flash", 1, frames=2,
                          scale=0.25, stereo=False, params=params)  # fmt: skip
    return request.param, [(f.cloud(), f.labels()) for f in ds.frames]


@pytest.mark.parametrize("extra_deg", [0.0, 8.0])
def test_level_tilted_twin_frames(flash, extra_deg: float) -> None:
    soil, frames = flash
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("xz", [extra_deg, -extra_deg / 2], degrees=True).as_matrix()
    for cloud, labels in frames:
        res = level_ground(cloud.transformed(tilt))
        ground = res.cloud.xyz[labels == GROUND]
        # Rough soil has no single plane: the tilt is that of its area-weighted plane.
        assert np.degrees(surface_tilt_rad(ground)) < 0.5, soil
        assert abs(np.median(ground[:, 2])) < 0.01
        assert np.median(res.cloud.xyz[labels >= 1000, 2]) > 0.1  # stalks stand up
