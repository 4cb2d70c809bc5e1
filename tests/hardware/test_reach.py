"""The glue between pipeline C and the arm: the mast camera's mount, robot poses, reach."""

import numpy as np

from hardware.config import RobotConfig
from hardware.kinematics import inverse
from hardware.reach import MAST_CAMERA_IN_ROBOT, arm_reachability, robot_pose, to_robot
from pipeline.cloud import apply_rigid


def _camera_pose(x: float, yaw: float) -> np.ndarray:
    """T_world_camera of a mast camera on a robot at (x, 0) with heading ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    T_world_robot = np.array([[c, -s, 0, x], [s, c, 0, 0.0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return T_world_robot @ MAST_CAMERA_IN_ROBOT


def test_the_mount_is_rigid_and_looks_left_one_metre_up() -> None:
    r = MAST_CAMERA_IN_ROBOT[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) > 0
    np.testing.assert_allclose(r[:, 2], [0, 1, 0])  # optical axis: robot +y (left)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1])  # image down: robot -z
    assert MAST_CAMERA_IN_ROBOT[2, 3] == 1.0


def test_robot_pose_and_points_round_trip() -> None:
    cam = _camera_pose(2.0, 0.3)
    T_world_robot = robot_pose(cam)
    np.testing.assert_allclose(T_world_robot[:3, 3], [2.0, 0.0, 0.0], atol=1e-12)
    # A point 0.5 m in front of the camera is 0.5 m to the robot's left, 1 m up.
    p = to_robot([0.0, 0.0, 0.5], cam, T_world_robot)
    np.testing.assert_allclose(p, [[0.025, 0.5, 1.0]], atol=1e-12)
    # From an earlier camera frame: the robot has moved on by 0.2 m along x.
    earlier = _camera_pose(1.8, 0.3)
    q = to_robot(apply_rigid([[0.0, 0.0, 0.5]], np.linalg.inv(earlier) @ cam), earlier,
                 T_world_robot)  # fmt: skip
    np.testing.assert_allclose(q, p, atol=1e-12)


def test_reachability_is_the_arms_ik_seen_from_the_camera() -> None:
    cfg = RobotConfig()
    reachable = arm_reachability(cfg)
    rng = np.random.default_rng(3)
    xyz = rng.uniform([-0.8, -1.0, 0.1], [0.8, 1.0, 1.2], (4000, 3))  # camera frame
    ok = reachable(xyz)
    expected = inverse(cfg.arm, cfg.stage, apply_rigid(xyz, MAST_CAMERA_IN_ROBOT)).ok
    np.testing.assert_array_equal(ok, expected)
    assert 0 < ok.sum() < len(ok)  # some points in reach, some not
    # A stalk 0.38 m to the left at the stage's mid height is reachable; 1.5 m away is not.
    near = np.array([[0.0, 0.0, 0.38]])
    far = np.array([[0.0, 0.0, 1.5]])
    assert reachable(near)[0] and not reachable(far)[0]
