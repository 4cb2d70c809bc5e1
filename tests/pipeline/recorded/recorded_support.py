"""Recordings the ingest tests write with rosbags' own writers: a rectified stereo pair of known
disparity with its CameraInfo, odometry and joint states; a depth camera's clouds."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.recorded.writer import BagWriter, WriteFormat

F_PX, BASELINE_M, DISPARITY_PX = 200.0, 0.1, 16
WIDTH, HEIGHT = 160, 120
DEPTH_M = F_PX * BASELINE_M / DISPARITY_PX  # 1.25 m
T0_NS = 1_700_000_000_000_000_000
FRAME_NS = 100_000_000  # 10 Hz frames
ODOM_NS, ODOM_OFFSET_NS = 20_000_000, 3_000_000  # 50 Hz odometry, 3 ms off the frames
JOINT_NS = 10_000_000
JOINTS = ["stage", "shoulder"]
LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
SUFFIX = {"ros1": ".bag", "mcap": ".mcap", "ros2-sqlite3": "", "ros2-mcap": ""}


def odom_pose(t_ns: int) -> np.ndarray:
    """The robot driving at 0.5 m/s along x, turning at 0.1 rad/s (T_odom_base)."""
    t = (t_ns - T0_NS) / 1e9
    a = 0.1 * t
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    pose[:3, 3] = (0.5 * t, 0.02 * t, 0.0)
    return pose


def joint_values(t_ns: int) -> list[float]:
    t = (t_ns - T0_NS) / 1e9
    return [0.1 + t, -0.5 * t]


def stereo_scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A textured fronto-parallel plane: the left image and the right one, every pixel
    ``DISPARITY_PX`` to the left in the right image (x_right = x_left - d)."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (HEIGHT, WIDTH + DISPARITY_PX, 3)).astype(np.uint8)
    scene = cv2.GaussianBlur(noise, (3, 3), 0.8)
    left = np.ascontiguousarray(scene[:, :WIDTH])
    right = np.ascontiguousarray(scene[:, DISPARITY_PX : DISPARITY_PX + WIDTH])
    return left, right


def intrinsics() -> np.ndarray:
    return np.array([[F_PX, 0, WIDTH / 2 - 0.5], [0, F_PX, HEIGHT / 2 - 0.5], [0, 0, 1.0]])


@dataclass
class Written:
    """What a test bag holds, to compare the dataset with."""

    path: Path
    frame_stamps: list[int] = field(default_factory=list)
    lefts: list[np.ndarray] = field(default_factory=list)
    joint_stamps: list[int] = field(default_factory=list)


def write_stereo_bag(
    path: Path,
    fmt: WriteFormat,
    *,
    frames: int = 3,
    compressed: bool = False,
    encoding: str = "rgb8",
    pad: int = 0,
    info_size: tuple[int, int] | None = None,
    backwards_at: int | None = None,
    odometry: bool = True,
    joints: bool = True,
) -> Written:
    """A stereo recording: ``frames`` pairs at 10 Hz (raw ``encoding`` images with ``pad``
    bytes of row padding, or PNG CompressedImages), their CameraInfo (of ``info_size``, default
    the images' own), 50 Hz odometry, 100 Hz joint states (one message of a second publisher
    naming only the shoulder). ``backwards_at``: that left image's stamp goes back before the
    first frame's."""
    out = Written(path)
    msgs: list[tuple[int, str, Any]] = []
    K = intrinsics()
    P = np.hstack([K, np.zeros((3, 1))])
    P_right = P.copy()
    P_right[0, 3] = -F_PX * BASELINE_M
    size = info_size or (WIDTH, HEIGHT)
    suffix = "/compressed" if compressed else ""
    with BagWriter(path, fmt) as w:
        for i in range(frames):
            t = T0_NS + i * FRAME_NS
            left, right = stereo_scene(i)
            stamp = T0_NS - 5_000_000 if i == backwards_at else t
            for topic, img, frame in ((LEFT, left, "left_optical"), (RIGHT, right, "right")):
                s = stamp if topic == LEFT else t
                if compressed:
                    png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
                    msg = w.compressed_image(png, "png", s, frame)
                else:
                    data = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if encoding == "bgr8" else img
                    msg = w.image(data, encoding, s, frame, pad=pad)
                msgs.append((t + (1000 if topic == RIGHT else 0), topic + suffix, msg))
            if i != backwards_at:
                out.frame_stamps.append(t)
                out.lefts.append(left)
            for info, p in (
                ("/stereo/left/camera_info", P),
                ("/stereo/right/camera_info", P_right),
            ):
                msgs.append((t + 2000, info, w.camera_info(size, K, p, t, "cam")))
        end = T0_NS + frames * FRAME_NS
        if odometry:
            for t in range(T0_NS - ODOM_NS + ODOM_OFFSET_NS, end, ODOM_NS):
                msgs.append((t, "/odom", w.odometry(odom_pose(t), t)))
        if joints:
            for t in range(T0_NS, end, JOINT_NS):
                msgs.append((t, "/joint_states", w.joint_state(JOINTS, t, joint_values(t))))
                out.joint_stamps.append(t)
            t = T0_NS + 5 * JOINT_NS + 1
            msgs.append((t, "/joint_states", w.joint_state(["shoulder"], t, [9.0], [1.5])))
            out.joint_stamps.append(t)
        for t, topic, msg in sorted(msgs, key=lambda m: m[0]):
            w.write(topic, msg, t)
    return out


def write_cloud_bag(
    path: Path, fmt: WriteFormat, *, frames: int = 3, frame_id: str = "camera_optical_frame"
) -> list[np.ndarray]:
    """A depth camera's clouds (camera frame: a plane 1 m ahead) at 10 Hz with odometry;
    returns the clouds' xyz."""
    rng = np.random.default_rng(7)
    dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8],
                   "itemsize": 16})  # fmt: skip
    clouds = []
    with BagWriter(path, fmt) as w:
        msgs: list[tuple[int, str, Any]] = []
        for i in range(frames):
            t = T0_NS + i * FRAME_NS
            pts = np.zeros(2000, dt)
            pts["x"], pts["y"] = rng.uniform(-0.5, 0.5, (2, 2000))
            pts["z"] = 1.0
            clouds.append(np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64))
            msgs.append((t, "/camera/points", w.pointcloud2(pts, t, frame_id)))
        for t in range(T0_NS - ODOM_NS + ODOM_OFFSET_NS, T0_NS + frames * FRAME_NS, ODOM_NS):
            msgs.append((t, "/odom", w.odometry(odom_pose(t), t)))
        for t, topic, msg in sorted(msgs, key=lambda m: m[0]):
            w.write(topic, msg, t)
    return clouds
