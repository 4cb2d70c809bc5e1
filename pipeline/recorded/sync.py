"""Time and frames for ingest: message stamps, stamps that go backwards, nearest-stamp matching,
odometry as poses, joint states gathered over time, and the sensor's mount (REP 103).

A message's time is its header stamp; a zero stamp (a driver that never set it) falls back to
the time the bag logged it. Matching is by the nearest stamp within a tolerance.

Frames (REP 103): a body is x forward, y left, z up; an optical frame (a camera's, OpenCV's
axes) is x right, y down, z forward. A cloud whose frame id ends in ``optical_frame`` (and every
stereo cloud, which is in the rectified left camera's frame) is turned by the optical rotation
into the body frame, so the world's +z is the cloud's vertical either way.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.twin.dataset import JointStates

R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: the optical frame's x (right), y (down), z (forward) in a REP 103 body frame."""


class RecordingWarning(UserWarning):
    """A message of a recording was skipped or could not be matched; the text names it."""


def stamp_ns(msg: Any, log_ns: int) -> int:
    """The message's header stamp in nanoseconds, or ``log_ns`` if it has none (zero)."""
    header = getattr(msg, "header", None)
    if header is None:
        return log_ns
    t = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return t if t > 0 else log_ns


def frame_id(msg: Any) -> str:
    header = getattr(msg, "header", None)
    return "" if header is None else str(header.frame_id)


def is_optical(frame: str) -> bool:
    return frame.endswith(("optical_frame", "_optical"))


def base_from_sensor(optical: bool) -> NDArray[np.float64]:
    """T_base_sensor: the optical rotation for an optical frame, else the identity (the sensor's
    own mount offset is not in a bag's messages; its tf tree is not read)."""
    t = np.eye(4)
    if optical:
        t[:3, :3] = R_BODY_OPTICAL
    return t


@dataclass
class Monotonic:
    """Stamps per topic must not go backwards: a message that does is skipped with a warning
    naming it."""

    last: dict[str, int] = field(default_factory=dict)
    skipped: int = 0

    def accept(self, topic: str, index: int, stamp: int) -> bool:
        prev = self.last.get(topic)
        if prev is not None and stamp < prev:
            self.skipped += 1
            warnings.warn(
                f"topic {topic} message {index}: its stamp ({stamp / 1e9:.6f} s) is "
                f"{(prev - stamp) / 1e9:.6f} s before the previous message's; skipped",
                RecordingWarning,
                stacklevel=2,
            )
            return False
        self.last[topic] = stamp
        return True


def nearest(stamps: NDArray[np.int64], t: int, tolerance_ns: int) -> int | None:
    """Index of the stamp in sorted ``stamps`` nearest to ``t``, if within the tolerance."""
    if len(stamps) == 0:
        return None
    i = int(np.searchsorted(stamps, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t))
    return best if abs(int(stamps[best]) - t) <= tolerance_ns else None


def quaternion_matrix(x: float, y: float, z: float, w: float) -> NDArray[np.float64]:
    """The rotation of a quaternion (normalised first; a zero one is the identity)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if n < 1e-12 or not np.isfinite(n):
        return np.eye(3)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def odometry_pose(msg: Any) -> NDArray[np.float64]:
    """T_odom_base (4x4) of a nav_msgs/Odometry."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(q.x, q.y, q.z, q.w)
    t[:3, 3] = (p.x, p.y, p.z)
    return t


@dataclass
class Track:
    """Stamped poses of one odometry topic, sorted by stamp."""

    stamps: list[int] = field(default_factory=list)
    poses: list[NDArray[np.float64]] = field(default_factory=list)
    _array: NDArray[np.int64] | None = None

    def add(self, stamp: int, pose: NDArray[np.float64]) -> None:
        """Add a pose; stamps come in order (:class:`Monotonic` skipped any that did not)."""
        self.stamps.append(stamp)
        self.poses.append(pose)
        self._array = None

    def __len__(self) -> int:
        return len(self.stamps)

    def at(self, t: int, tolerance_ns: int) -> NDArray[np.float64] | None:
        if self._array is None:
            self._array = np.asarray(self.stamps, dtype=np.int64)
        i = nearest(self._array, t, tolerance_ns)
        return None if i is None else self.poses[i]


JOINT_FIELDS = ("position", "velocity", "effort")


@dataclass
class JointLog:
    """sensor_msgs/JointState messages gathered into :class:`JointStates` (one column per joint
    name in order of first appearance; NaN where a message does not give a value)."""

    names: list[str] = field(default_factory=list)
    rows: list[tuple[int, dict[str, tuple[float, float, float]]]] = field(default_factory=list)

    def add(self, stamp: int, msg: Any, where: str) -> None:
        names = [str(n) for n in msg.name]
        values = [np.asarray(getattr(msg, k), dtype=np.float64) for k in JOINT_FIELDS]
        if any(len(v) not in (0, len(names)) for v in values):
            warnings.warn(
                f"{where}: {len(names)} joint names but {', '.join(str(len(v)) for v in values)} "
                "positions, velocities, efforts; skipped",
                RecordingWarning,
                stacklevel=2,
            )
            return
        row = {}
        for j, n in enumerate(names):
            if n not in self.names:
                self.names.append(n)
            row[n] = tuple(float(v[j]) if len(v) else np.nan for v in values)
        self.rows.append((stamp, row))  # type: ignore[arg-type]

    def states(self) -> JointStates | None:
        if not self.rows:
            return None
        order = sorted(range(len(self.rows)), key=lambda i: self.rows[i][0])
        out = np.full((3, len(order), len(self.names)), np.nan)
        col = {n: j for j, n in enumerate(self.names)}
        for r, i in enumerate(order):
            for n, vals in self.rows[i][1].items():
                out[:, r, col[n]] = vals
        stamps = np.array([self.rows[i][0] for i in order], dtype=np.int64)
        return JointStates(stamps, tuple(self.names), out[0], out[1], out[2])
