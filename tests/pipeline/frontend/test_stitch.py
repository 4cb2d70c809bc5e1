"""ICP stitching: recovers the true relative poses from drifting odometry and from identity,
the stitched cloud matches the truth-posed cloud, a pair ICP cannot improve keeps its start and
says why (never raising), the filters and the noise-scaled kernel do their part, and bad input
is refused."""

import numpy as np
import pytest
from frontend_scenes import PLANT, drifted, frames, relative_error, scene
from scipy.spatial import cKDTree

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.icp import kernel_m, prepare_frame
from pipeline.frontend.params import IcpStage, StitchParams
from pipeline.frontend.stitch import (
    PairFit,
    check_rigid,
    read_poses,
    register_clouds,
    stitch_clouds,
    write_poses,
)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(7)
    clouds, poses = frames(rng, scene(rng))
    return clouds, poses, drifted(rng, poses, 0.03, 2.0)


def _check_relative(result, poses: np.ndarray) -> None:
    est = result.pose_arrays()
    for i in range(1, len(poses)):
        t_err, r_err = relative_error(
            np.linalg.inv(poses[i - 1]) @ poses[i], np.linalg.inv(est[i - 1]) @ est[i]
        )
        assert t_err <= 0.005, f"pair {i}: {t_err * 1000:.1f} mm"
        assert r_err <= 0.5, f"pair {i}: {r_err:.2f} deg"


def test_odometry_start_recovers_relative_poses(data) -> None:
    clouds, poses, odo = data
    res = stitch_clouds(clouds, odo)
    _check_relative(res, poses)
    assert [p.index for p in res.pairs] == [1, 2, 3, 4] and res.kept_start == []
    for p in res.pairs:
        assert p.accepted and p.start == "odometry" and "improved" in p.reason
        assert p.fitness > p.start_fitness and p.correction_m > 0.002
    np.testing.assert_allclose(res.pose_arrays()[0], odo[0])


def test_identity_start_recovers_relative_poses(data) -> None:
    clouds, poses, _ = data
    res = stitch_clouds(clouds)
    _check_relative(res, poses)
    assert all(p.accepted and p.start == "translation search" for p in res.pairs)
    np.testing.assert_allclose(res.pose_arrays()[0], np.eye(4))


def test_stitched_cloud_matches_truth_posed_cloud(data) -> None:
    clouds, poses, odo = data
    res = stitch_clouds(clouds, odo)
    first_inv = np.linalg.inv(poses[0])
    truth = PointCloud.concatenate(
        [c.transformed(first_inv @ p) for c, p in zip(clouds, poses, strict=True)]
    )
    assert len(res.cloud) == len(truth)
    # Same points in the same order: per-point distance to the truth-posed copy.
    dist = np.linalg.norm(res.cloud.xyz - truth.xyz, axis=1)
    assert np.percentile(dist, 95) < 0.01
    d_nn, _ = cKDTree(truth.xyz[::5]).query(res.cloud.xyz[::50])
    assert np.median(d_nn) < 0.01
    # The same registration without the merge (Open3D's parallel sums differ in the last bits).
    poses_only, pairs = register_clouds(clouds, odo)
    np.testing.assert_allclose(poses_only, res.pose_arrays(), atol=1e-9)
    assert [p.accepted for p in pairs] == [p.accepted for p in res.pairs]


def test_pair_without_overlap_keeps_its_start_and_says_so(data) -> None:
    clouds, _, odo = data
    shift = np.eye(4)
    shift[0, 3] = 5.0
    far = clouds[1].transformed(shift)
    for o, start in ((None, "translation search"), (odo[:2], "odometry")):
        res = stitch_clouds([clouds[0], far], o)
        (pair,) = res.pairs
        assert not pair.accepted and res.kept_start == [1]
        assert pair.start == start and "do not overlap" in pair.reason
        assert pair.fitness == 0.0 and pair.start_fitness == 0.0
    # With odometry the second pose is the odometry's, exactly.
    np.testing.assert_allclose(res.pose_arrays(), odo[:2])


def test_pair_icp_makes_worse_keeps_the_odometry(data) -> None:
    clouds, poses, _ = data
    # Exact odometry and a stage that is nearly plain least squares over 0.5 m: ICP drags the
    # frames by what they do not share; the fitness at the finest scale sees it.
    bad = StitchParams(
        stages=[
            IcpStage(voxel_m=0.1, max_correspondence_m=0.5, max_iterations=5, tukey_m=1.0),
            IcpStage(voxel_m=0.006, max_correspondence_m=0.018, max_iterations=1),
        ]
    )
    res = stitch_clouds(clouds, poses, bad)
    assert res.kept_start == [1, 2, 3, 4]
    assert max(p.correction_m for p in res.pairs) > 0.01  # ICP did move them
    for p in res.pairs:
        assert "does not beat" in p.reason and p.fitness <= p.start_fitness
    np.testing.assert_allclose(res.pose_arrays(), poses, atol=1e-9)


def test_correction_beyond_what_odometry_can_be_off_keeps_the_odometry(data) -> None:
    clouds, _, odo = data
    params = StitchParams(max_odometry_correction_m=0.002)
    res = stitch_clouds(clouds[:3], odo[:3], params)
    assert res.kept_start == [1, 2]
    assert all("beyond the 2.0 mm" in p.reason for p in res.pairs)
    np.testing.assert_allclose(res.pose_arrays(), odo[:3], atol=1e-9)


def test_frame_with_too_few_points(data) -> None:
    clouds, _, odo = data
    few = [clouds[0], clouds[1].select(np.arange(2)), clouds[2]]
    # With odometry the frame is placed by it; both of its pairs say why.
    res = stitch_clouds(few, odo[:3])
    assert res.kept_start == [1, 2]
    assert all("too few points" in p.reason and p.rmse_m is None for p in res.pairs)
    np.testing.assert_allclose(res.pose_arrays(), odo[:3], atol=1e-9)
    with pytest.raises(StalkbotError, match="at least 3"):
        stitch_clouds(few)


def _plane(rng: np.random.Generator, n: int, z_m: float, rgb=PLANT) -> PointCloud:
    xyz = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), np.full(n, z_m)])
    return PointCloud(xyz, np.tile(np.asarray(rgb, np.uint8), (n, 1)))


def test_filters_before_matching() -> None:
    rng = np.random.default_rng(1)
    surface = _plane(rng, 200_000, 0.5)  # about 45 points per 6 mm voxel
    dark = _plane(rng, 50_000, 0.6, rgb=(10, 12, 8))
    beyond = _plane(rng, 50_000, 1.5)
    n_stray = 3_000  # mismatched pixels: alone in their voxels
    stray = PointCloud(
        np.column_stack(
            [rng.uniform(-0.2, 0.2, n_stray), rng.uniform(-0.2, 0.2, n_stray),
             rng.uniform(0.3, 0.9, n_stray)]
        ),
        np.tile(PLANT, (n_stray, 1)),
    )  # fmt: skip
    cloud = PointCloud.concatenate([surface, dark, beyond, stray])
    params = StitchParams()
    fine = prepare_frame(cloud, params).xyz[params.finest]
    off = np.abs(fine[:, 2] - 0.5) > 0.003
    assert len(fine) > 3000 and off.sum() < 0.002 * len(fine)
    # Each filter alone lets its points through when the others are off.
    only_dark = params.model_copy(update={"min_voxel_share": 0.0, "sor_std_ratio": None})
    kept = prepare_frame(PointCloud.concatenate([surface, dark]), only_dark).xyz[params.finest]
    assert not np.any(np.abs(kept[:, 2] - 0.6) < 0.003)
    no_dark = only_dark.model_copy(update={"dark_min_rgb": None})
    kept = prepare_frame(PointCloud.concatenate([surface, dark]), no_dark).xyz[params.finest]
    assert np.any(np.abs(kept[:, 2] - 0.6) < 0.003)
    kept = prepare_frame(PointCloud.concatenate([surface, beyond]), no_dark).xyz[params.finest]
    assert kept[:, 2].max() < 0.51
    noisy = prepare_frame(PointCloud.concatenate([surface, stray]), no_dark).xyz[params.finest]
    assert (np.abs(noisy[:, 2] - 0.5) > 0.003).sum() > 0.8 * n_stray
    # A cloud with about one point per voxel keeps them all: the density test is relative.
    sparse = _plane(rng, 3_000, 0.5)
    density_only = params.model_copy(update={"sor_std_ratio": None})
    unfiltered = density_only.model_copy(update={"min_voxel_share": 0.0})
    assert len(prepare_frame(sparse, density_only).xyz[params.finest]) == len(
        prepare_frame(sparse, unfiltered).xyz[params.finest]
    )
    # Statistical outlier removal takes a small blob the density test keeps.
    blob = PointCloud(rng.normal([0.0, 0.0, 0.8], 0.002, (2_000, 3)), np.tile(PLANT, (2_000, 1)))
    with_blob = PointCloud.concatenate([surface, blob])
    no_sor = params.model_copy(update={"sor_std_ratio": None})
    assert prepare_frame(with_blob, no_sor).xyz[params.finest][:, 2].max() > 0.79
    assert prepare_frame(with_blob, params).xyz[params.finest][:, 2].max() < 0.51


def test_kernel_is_scaled_to_the_measured_noise() -> None:
    params = StitchParams()
    stage = params.stages[-1]
    rng = np.random.default_rng(2)
    for sigma in (0.0005, 0.002):
        k, measured = kernel_m(rng.normal(0.0, sigma, 5000), stage, params)
        assert measured == pytest.approx(sigma, rel=0.05)
        assert k == pytest.approx(params.kernel_sigmas * measured)
    assert kernel_m(rng.normal(0.0, 1e-6, 5000), stage, params)[0] == params.min_kernel_m
    assert kernel_m(rng.normal(0.0, 1.0, 5000), stage, params)[0] == stage.max_correspondence_m
    assert kernel_m(np.zeros(5), stage, params) == (stage.max_correspondence_m, None)
    fixed = stage.model_copy(update={"tukey_m": 0.004})
    assert kernel_m(rng.normal(0.0, 0.001, 5000), fixed, params)[0] == 0.004


def test_pairs_measure_the_clouds_noise(data) -> None:
    clouds, poses, odo = data
    rng = np.random.default_rng(3)
    # The frames carry 2 mm of noise; add 4 mm more.
    noisier = [PointCloud(c.xyz + rng.normal(0, 0.004, c.xyz.shape), c.rgb) for c in clouds]
    calm, rough = stitch_clouds(clouds[:3], odo[:3]), stitch_clouds(noisier[:3], odo[:3])
    for a, b in zip(calm.pairs, rough.pairs, strict=True):
        assert a.noise_m is not None and b.noise_m is not None and b.inlier_m is not None
        assert b.noise_m > 1.5 * a.noise_m
        finest = StitchParams().stages[-1]
        assert b.inlier_m == pytest.approx(
            min(StitchParams().kernel_sigmas * b.noise_m, finest.max_correspondence_m)
        )
    _check_relative(rough, poses[:3])


def test_reports_serialise(data) -> None:
    clouds, _, odo = data
    res = stitch_clouds([clouds[0], clouds[1].select(np.arange(2))], odo[:2])
    (pair,) = res.pairs
    assert PairFit.model_validate_json(pair.model_dump_json()) == pair
    assert pair.noise_m is None and np.allclose(pair.transform, np.linalg.inv(odo[0]) @ odo[1])


def test_bad_odometry(data, tmp_path) -> None:
    clouds, poses, _ = data
    with pytest.raises(StalkbotError, match="5 clouds but 4 odometry poses"):
        stitch_clouds(clouds, poses[:4])
    skewed = poses.copy()
    skewed[2, :3, :3] *= 1.1
    with pytest.raises(StalkbotError, match="odometry pose 2 is not a rigid"):
        stitch_clouds(clouds, skewed)
    with pytest.raises(StalkbotError, match="at least one"):
        stitch_clouds([])


def test_single_cloud_is_returned_as_is(data) -> None:
    clouds, _, odo = data
    res = stitch_clouds(clouds[:1])
    np.testing.assert_array_equal(res.cloud.xyz, clouds[0].xyz)
    assert res.pairs == []
    res = stitch_clouds(clouds[:1], odo[:1])
    np.testing.assert_array_equal(res.cloud.xyz, clouds[0].xyz)
    np.testing.assert_allclose(res.pose_arrays(), odo[:1])


def test_poses_file_round_trip_and_checks(tmp_path, data) -> None:
    _, poses, _ = data
    path = write_poses(poses, tmp_path / "poses.json")
    np.testing.assert_allclose(read_poses(path), poses)
    bad = tmp_path / "bad.json"
    bad.write_text("[[1, 2], [3, 4]]")
    with pytest.raises(StalkbotError, match="4x4"):
        read_poses(bad)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(StalkbotError, match="not a rigid"):
        check_rigid(mirror)


def test_params_round_trip() -> None:
    p = StitchParams()
    assert StitchParams.model_validate_json(p.model_dump_json()) == p
    # The coarse stage is the thesis's (6.1.2).
    assert p.stages[0].voxel_m == 0.03 and p.stages[0].max_correspondence_m == 0.15
    assert p.finest == len(p.stages) - 1
    with pytest.raises(ValueError):
        StitchParams(stages=[])
    with pytest.raises(ValueError, match="min_depth_m"):
        StitchParams(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ValueError, match="RGB"):
        StitchParams(dark_min_rgb=(300, 0, 0))
