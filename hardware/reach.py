"""Where the arm reaches, seen from the mast camera: the glue between pipeline C and the arm.

Pipeline C finds grasp points in the mast camera's frame (:mod:`pipeline.grasp`); the arm
works in the robot frame (:mod:`hardware.kinematics`). This module holds the camera's mount on
the robot and the transforms between the two, and turns the arm's inverse kinematics into the
reachability test pipeline C prunes with. The command line and the server both import it, so
the robot is placed the same way everywhere.

The robot frame's origin is the stage's foot on the ground, +x forward, +y left, +z up.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hardware.config import RobotConfig
from hardware.kinematics import inverse
from pipeline.cloud import apply_rigid

F64 = NDArray[np.float64]

MAST_CAMERA_IN_ROBOT: F64 = np.array(
    [[1.0, 0.0, 0.0, 0.025], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
)
"""T_robot_camera of the S7 on the mast (thesis 7.2): camera x = robot +x (forward), camera y
(down) = robot -z, optical axis = robot +y (left, towards the row); 1.0 m up, 25 mm ahead of the
stage axis."""


def robot_pose(T_world_camera: ArrayLike, T_robot_camera: ArrayLike = MAST_CAMERA_IN_ROBOT) -> F64:
    """T_world_robot of the robot whose mast camera is at ``T_world_camera``."""
    return np.asarray(T_world_camera, dtype=np.float64) @ np.linalg.inv(T_robot_camera)


def to_robot(points: ArrayLike, T_world_frame: ArrayLike, T_world_robot: ArrayLike) -> F64:
    """(N, 3) points given in the frame ``T_world_frame`` (e.g. a stitched cloud's first
    camera), in the robot frame of the robot at ``T_world_robot``."""
    T_robot_frame = np.linalg.inv(T_world_robot) @ np.asarray(T_world_frame, dtype=np.float64)
    return apply_rigid(np.atleast_2d(points), T_robot_frame)


def arm_reachability(
    config: RobotConfig | None = None, T_robot_camera: ArrayLike = MAST_CAMERA_IN_ROBOT
) -> Callable[[F64], NDArray[np.bool_]]:
    """Points in the mast camera's frame -> can the arm reach them (closed-form IK, joint and
    stage limits of ``config``), with the robot standing where that camera is."""
    cfg = config or RobotConfig()
    mount = np.asarray(T_robot_camera, dtype=np.float64)

    def reachable(xyz: F64) -> NDArray[np.bool_]:
        return inverse(cfg.arm, cfg.stage, apply_rigid(xyz, mount)).ok

    return reachable
