"""ICP stitching: recovers the true relative poses from drifting odometry and from identity,
the stitched cloud matches the truth-posed cloud, and bad input is refused."""

import numpy as np
import pytest
from frontend_scenes import drifted, frames, relative_error, scene
from scipy.spatial import cKDTree

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.stitch import (
    StitchParams,
    check_rigid,
    read_poses,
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
    assert len(res.pairs) == 4 and all(p.fitness > 0.5 for p in res.pairs)
    np.testing.assert_allclose(res.pose_arrays()[0], odo[0])


def test_identity_start_recovers_relative_poses(data) -> None:
    clouds, poses, _ = data
    res = stitch_clouds(clouds)
    _check_relative(res, poses)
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


def test_refuses_pair_that_does_not_overlap(data) -> None:
    clouds, _, _ = data
    far = clouds[1].transformed(
        np.array([[1, 0, 0, 5.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    )
    with pytest.raises(StalkbotError, match="did not converge"):
        stitch_clouds([clouds[0], far])


def test_bad_odometry(data, tmp_path) -> None:
    clouds, poses, _ = data
    with pytest.raises(StalkbotError, match="5 clouds but 4 odometry poses"):
        stitch_clouds(clouds, poses[:4])
    skewed = poses.copy()
    skewed[2, :3, :3] *= 1.1
    with pytest.raises(StalkbotError, match="odometry pose 2 is not a rigid"):
        stitch_clouds(clouds, skewed)
    with pytest.raises(StalkbotError, match="at least 3"):
        stitch_clouds([clouds[0], PointCloud(np.zeros((2, 3)))])
    with pytest.raises(StalkbotError, match="at least one"):
        stitch_clouds([])


def test_single_cloud_is_returned_as_is(data) -> None:
    clouds, _, _ = data
    res = stitch_clouds(clouds[:1])
    np.testing.assert_array_equal(res.cloud.xyz, clouds[0].xyz)
    assert res.pairs == []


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
    assert p.stages[0].voxel_m == 0.03 and p.stages[0].max_correspondence_m == 0.15
    with pytest.raises(ValueError):
        StitchParams(stages=[])
