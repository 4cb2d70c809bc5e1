"""Writing recordings with ``rosbags``' own writers: ROS 1 bags, ROS 2 bags (SQLite 3 or MCAP
storage) and single MCAP files, and the standard messages ingest reads, built for either ROS.

The ingest benchmark writes its synthetic PointCloud2 bags with it, and the tests their stereo,
odometry and joint-state bags, so what ingest reads is what ``rosbags`` writes, not a copy of
our own reader's assumptions.

ROS 1 and ROS 2 spell a few things differently (a ROS 1 header has a ``seq``; CameraInfo's
matrices are ``K``, ``D``, ``R``, ``P`` in ROS 1, ``k``, ``d``, ``r``, ``p`` in ROS 2); the
builders here take care of it.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from pipeline.recorded.pointcloud2 import DATATYPES

WriteFormat = Literal["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]
WRITE_FORMATS: tuple[WriteFormat, ...] = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")
_CODES = {v: k for k, v in DATATYPES.items()}


class BagWriter:
    """A new recording at ``path`` (``.bag`` for ROS 1, a folder for a ROS 2 bag, ``.mcap``
    for a single MCAP file). Use as a context manager; topics are added on first write."""

    def __init__(self, path: Path | str, fmt: WriteFormat) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path, self.format = Path(path), fmt
        self.ros1 = fmt == "ros1"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self._connections: dict[str, Any] = {}
        self._seq = 0
        self._tmp: Path | None = None
        self._writer: Any = None

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        if self.ros1:
            self._writer = Writer1(self.path)
        else:
            target = self.path
            if self.format == "mcap":  # a bag folder beside it, whose one file is moved out
                self._tmp = Path(tempfile.mkdtemp(prefix=".mcap-", dir=self.path.parent))
                target = self._tmp / "bag"
            plugin = StoragePlugin.SQLITE3 if self.format == "ros2-sqlite3" else StoragePlugin.MCAP
            self._writer = Writer2(target, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._writer.close()
        if self._tmp is not None:
            if exc is None:
                (self._tmp / "bag" / "bag.mcap").rename(self.path)
            shutil.rmtree(self._tmp, ignore_errors=True)

    @property
    def types(self) -> dict[str, Any]:
        """Message classes by type name (``sensor_msgs/msg/Image``...)."""
        return self.typestore.types  # type: ignore[no-any-return]

    def serialize(self, msg: Any, msgtype: str) -> bytes | memoryview:
        if self.ros1:
            return self.typestore.serialize_ros1(msg, msgtype)  # type: ignore[no-any-return]
        return self.typestore.serialize_cdr(msg, msgtype)  # type: ignore[no-any-return]

    def write(self, topic: str, msg: Any, log_ns: int) -> None:
        """Write ``msg`` on ``topic`` as logged at ``log_ns``."""
        msgtype = msg.__msgtype__
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = conn
        self._writer.write(conn, log_ns, self.serialize(msg, msgtype))

    def write_raw(self, topic: str, msgtype: str, data: bytes | memoryview, log_ns: int) -> None:
        """Write an already serialised message (the benchmark reuses one payload)."""
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = conn
        self._writer.write(conn, log_ns, data)

    # -- messages ---------------------------------------------------------------------------

    def header(self, stamp_ns: int, frame: str) -> Any:
        t = self.types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        if self.ros1:
            self._seq += 1
            return self.types["std_msgs/msg/Header"](seq=self._seq, stamp=t, frame_id=frame)
        return self.types["std_msgs/msg/Header"](stamp=t, frame_id=frame)

    def pointcloud2(
        self, points: NDArray[np.void], stamp_ns: int, frame: str, *, row_pad: int = 0
    ) -> Any:
        """A PointCloud2 of a structured array, (N,) unorganised or (H, W) organised, its
        fields, offsets, item size and byte order as the array's dtype has them; ``row_pad``
        bytes of padding after each row."""
        arr = points.reshape(1, -1) if points.ndim == 1 else points
        dt = arr.dtype
        assert dt.names is not None
        fields = []
        big = False
        for name in dt.names:
            sub, offset = dt.fields[name][:2]  # type: ignore[index]
            base, count = (sub.base, int(np.prod(sub.shape))) if sub.shape else (sub, 1)
            big = big or base.byteorder == ">"
            fields.append(
                self.types["sensor_msgs/msg/PointField"](
                    name=name, offset=offset, datatype=_CODES[base.str[1:]], count=count
                )
            )
        h, w = arr.shape
        rows = np.frombuffer(np.ascontiguousarray(arr).tobytes(), np.uint8).reshape(h, -1)
        if row_pad:
            rows = np.hstack([rows, np.zeros((h, row_pad), np.uint8)])
        return self.types["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame), height=h, width=w, fields=fields,
            is_bigendian=big, point_step=dt.itemsize, row_step=rows.shape[1],
            data=rows.reshape(-1), is_dense=False,
        )  # fmt: skip

    def image(
        self, img: NDArray[Any], encoding: str, stamp_ns: int, frame: str, pad: int = 0
    ) -> Any:
        """A sensor_msgs/Image of ``img`` as laid out for ``encoding``, rows padded by ``pad``."""
        h, w = img.shape[:2]
        rows = np.frombuffer(np.ascontiguousarray(img).tobytes(), np.uint8).reshape(h, -1)
        if pad:
            rows = np.hstack([rows, np.zeros((h, pad), np.uint8)])
        return self.types["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame), height=h, width=w, encoding=encoding,
            is_bigendian=img.dtype.byteorder == ">", step=rows.shape[1], data=rows.reshape(-1),
        )  # fmt: skip

    def compressed_image(self, data: bytes, fmt: str, stamp_ns: int, frame: str) -> Any:
        return self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame), format=fmt, data=np.frombuffer(data, np.uint8)
        )

    def camera_info(
        self,
        size: tuple[int, int],
        K: NDArray[np.float64],
        P: NDArray[np.float64],
        stamp_ns: int,
        frame: str,
        D: NDArray[np.float64] | None = None,
        R: NDArray[np.float64] | None = None,
    ) -> Any:
        """A sensor_msgs/CameraInfo (``size`` = width, height), plumb_bob model."""
        mats = {
            "d": np.zeros(5) if D is None else np.asarray(D, np.float64),
            "k": np.asarray(K, np.float64).reshape(9),
            "r": (np.eye(3) if R is None else np.asarray(R, np.float64)).reshape(9),
            "p": np.asarray(P, np.float64).reshape(12),
        }
        if self.ros1:
            mats = {k.upper(): v for k, v in mats.items()}
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.types["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp_ns, frame), height=size[1], width=size[0],
            distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **mats,
        )  # fmt: skip

    def odometry(self, pose: NDArray[np.float64], stamp_ns: int, frame: str = "odom") -> Any:
        """A nav_msgs/Odometry of the 4x4 ``pose`` (T_odom_base)."""
        T = self.types
        q = _quaternion(np.asarray(pose)[:3, :3])
        p = np.asarray(pose)[:3, 3]
        pose_msg = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, frame), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose_msg, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )  # fmt: skip

    def joint_state(
        self,
        names: list[str],
        stamp_ns: int,
        position: list[float] | None = None,
        velocity: list[float] | None = None,
        effort: list[float] | None = None,
    ) -> Any:
        def arr(v: list[float] | None) -> NDArray[np.float64]:
            return np.asarray(v if v is not None else [], dtype=np.float64)

        return self.types["sensor_msgs/msg/JointState"](
            header=self.header(stamp_ns, ""), name=list(names), position=arr(position),
            velocity=arr(velocity), effort=arr(effort),
        )  # fmt: skip


def _quaternion(r: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method, the stable branch)."""
    tr = float(np.trace(r))
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        return ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4)
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = s / 4
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    q[3] = (r[k, j] - r[j, k]) / s
    return q[0], q[1], q[2], q[3]
