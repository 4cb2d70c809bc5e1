"""True camera poses along the row and wheel odometry that drifts.

The robot drives along +x, wandering a little in heading and sideways; the camera rides on it
at the profile's mount (height above the ground under the robot, pitch), shaken slightly per
frame (the mast oscillates, thesis 3.2.2). Wheel odometry integrates the true planar steps with
a per-run scale error, per-step noise and a heading drift, starting at the true first pose, so
its error grows with distance (about 1-2 % of the distance travelled by default). It knows
nothing of the per-frame shake. Optionally its attitude drifts too (roll and pitch growing with
distance, and the height it integrates from that pitch), as odometry fused with a drifting
tilt estimate does; with :meth:`OdometryParams.rough` five frames end up to 3 cm / 1.5 deg off.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.twin.cameras import CameraProfile
from pipeline.twin.params import MotionParams, OdometryParams
from pipeline.twin.specs import Ground

F64 = NDArray[np.float64]


def rotation_camera_in_robot(pitch_rad: float) -> F64:
    """Columns: camera x (right) = +x, y (down), z (forward, towards +y pitched up)."""
    fwd = np.array([0.0, np.cos(pitch_rad), np.sin(pitch_rad)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    return np.column_stack([right, down, fwd])


def _rot(axis: F64, angle: float) -> F64:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _planar(x: float, y: float, yaw: float, z: float) -> F64:
    t = np.eye(4)
    t[:3, :3] = _rot(np.array([0.0, 0.0, 1.0]), yaw)
    t[:3, 3] = (x, y, z)
    return t


def _mount(profile: CameraProfile) -> F64:
    t = np.eye(4)
    t[:3, :3] = rotation_camera_in_robot(profile.pitch_rad)
    return t


def trajectory(
    profile: CameraProfile,
    frames: int,
    x_start_m: float,
    ground: Ground,
    motion: MotionParams,
    rng: np.random.Generator,
) -> tuple[list[F64], F64]:
    """True T_world_camera per frame and the robot's planar poses (frames, 3: x, y, yaw)."""
    phase = rng.uniform(0, 2 * np.pi)
    wavelength = rng.uniform(2.0, 6.0)
    planar = np.zeros((frames, 3))
    x, y = x_start_m, 0.0
    for i in range(frames):
        yaw = motion.heading_wander_rad * np.sin(2 * np.pi * x / wavelength + phase)
        planar[i] = (x, y, yaw)
        x += profile.step_m * np.cos(yaw)
        y += profile.step_m * np.sin(yaw)
    poses = []
    mount = _mount(profile)
    for px, py, yaw in planar:
        z = float(ground.height(px, py)) + profile.mount_height_m
        t = _planar(px, py, yaw, z) @ mount
        shake = np.eye(4)
        shake[:3, :3] = _rot(rng.normal(0, 1, 3), rng.normal(0.0, motion.shake_rad))
        shake[:3, 3] = rng.normal(0.0, motion.shake_m, 3)
        poses.append(t @ shake)
    return poses, planar


def odometry(
    profile: CameraProfile,
    planar: F64,
    z_m: float,
    params: OdometryParams,
    rng: np.random.Generator,
) -> list[F64]:
    """Odometry T_world_camera per frame: the true first pose, then drifting dead reckoning
    (planar: the camera height stays ``z_m``)."""
    scale = 1.0 + rng.normal(0.0, params.scale_error_sd)
    yaw_rate = rng.normal(0.0, params.yaw_drift_sd_rad_per_m)
    mount = _mount(profile)
    x, y, yaw = planar[0]
    est = [(x, y, yaw)]
    for i in range(1, len(planar)):
        dx, dy = planar[i, :2] - planar[i - 1, :2]
        # The step in the robot's own frame, as the wheels measured it.
        c, s = np.cos(planar[i - 1, 2]), np.sin(planar[i - 1, 2])
        fwd, side = c * dx + s * dy, -s * dx + c * dy
        dist = float(np.hypot(dx, dy))
        fwd *= scale * (1.0 + rng.normal(0.0, params.step_noise_sd))
        dyaw = planar[i, 2] - planar[i - 1, 2]
        dyaw += yaw_rate * dist + rng.normal(0.0, params.yaw_noise_sd_rad_per_sqrt_m) * np.sqrt(
            dist
        )
        x += np.cos(yaw) * fwd - np.sin(yaw) * side
        y += np.sin(yaw) * fwd + np.cos(yaw) * side
        yaw += dyaw
        est.append((x, y, yaw))
    odo = [_planar(ex, ey, eyaw, z_m) @ mount for ex, ey, eyaw in est]
    # Drawn only when enabled, after everything else: default odometry stays as it was.
    if params.tilt_drift_sd_rad_per_m > 0.0:
        _tilt(odo, planar, mount, rng.normal(0.0, params.tilt_drift_sd_rad_per_m, 2))
    return odo


def _tilt(odo: list[F64], planar: F64, mount: F64, rates_rad_per_m: F64) -> None:
    """Roll (about the robot's forward axis) and pitch (about its left axis) growing at
    ``rates_rad_per_m`` with the distance driven, applied to ``odo`` in place; the height
    follows the pitch as dead reckoning integrates it."""
    dist = np.r_[0.0, np.cumsum(np.hypot(*np.diff(planar[:, :2], axis=0).T))]
    climb = 0.0
    for i in range(1, len(odo)):
        pitch_mid = 0.5 * (dist[i] + dist[i - 1]) * rates_rad_per_m[1]
        climb -= np.sin(pitch_mid) * (dist[i] - dist[i - 1])
        roll, pitch = dist[i] * rates_rad_per_m
        att = np.eye(4)
        att[:3, :3] = _rot(np.array([1.0, 0.0, 0.0]), roll) @ _rot(np.array([0.0, 1.0, 0.0]), pitch)
        robot = odo[i] @ np.linalg.inv(mount)
        robot[2, 3] += climb
        odo[i] = robot @ att @ mount
