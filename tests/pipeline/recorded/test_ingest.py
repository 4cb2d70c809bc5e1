"""Ingest end to end: the real Luminar bag (ROS 1, lidar), and recordings written here with
rosbags' own writers (ROS 1, ROS 2 on SQLite 3 and on MCAP storage, single MCAP files) carrying
a stereo pair with CameraInfo, odometry and joint states; bad recordings and bad messages."""

from __future__ import annotations

import json
import pickle
import shutil
import sqlite3
import struct
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from recorded_support import (
    DEPTH_M,
    JOINTS,
    LEFT,
    ODOM_OFFSET_NS,
    RIGHT,
    SUFFIX,
    T0_NS,
    joint_values,
    odom_pose,
    write_cloud_bag,
    write_stereo_bag,
)

from pipeline.cloud import NonFinitePointsWarning
from pipeline.errors import InputFileError, StalkbotError
from pipeline.frontend.params import SgbmParams
from pipeline.recorded.bag import list_topics
from pipeline.recorded.ingest import IngestParams, ingest_bag
from pipeline.recorded.sync import R_BODY_OPTICAL, RecordingWarning
from pipeline.recorded.topics import IngestTopics
from pipeline.recorded.writer import BagWriter
from pipeline.twin.dataset import load_dataset

LUMINAR_POINTS = [35707, 36055, 36267, 36457, 36336]
FAST_STEREO = IngestParams(stereo=SgbmParams(num_disparities=32, block_size=5))
OPTICAL = np.eye(4)
OPTICAL[:3, :3] = R_BODY_OPTICAL


@pytest.fixture(scope="module")
def luminar(shared_data: Path) -> Path:
    return shared_data / "rosbag_luminar" / "test.bag"


def luminar_raw(bag: Path) -> list[tuple[int, bytes]]:
    """Each cloud message's header stamp and payload, straight from rosbags' reader."""
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == "/luminar_pointcloud"]
        for c, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            out.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, bytes(m.data)))
    return out


def test_the_luminar_bag_ingests_to_its_own_points(luminar: Path, tmp_path: Path) -> None:
    with pytest.warns(RecordingWarning, match=r"odometry topic /base_pose_ground_truth: no "
                      r"message within 0.05 s of any frame"):  # fmt: skip
        ds = ingest_bag(luminar, tmp_path / "ds")
    assert [len(f.cloud()) for f in ds.frames] == LUMINAR_POINTS
    m = ds.manifest
    assert m.profile == "recorded" and m.seed is None and m.calibration is None
    assert m.sensor_frame == "luminar_lidar" and m.joint_states is None and m.truth is None
    assert m.generator is not None
    assert m.generator["source"] == {"bag": "test.bag", "format": "ros1", "topics": {
        "cloud": "/luminar_pointcloud", "odometry": "/base_pose_ground_truth"}}  # fmt: skip
    raw = luminar_raw(luminar)
    for frame, (stamp, data) in zip(ds.frames, raw, strict=True):
        assert frame.entry.stamp_ns == stamp
        # The Stage odometry runs on another clock: no pose from it, the lidar's own frame.
        np.testing.assert_array_equal(frame.pose, np.eye(4))
        assert frame.odometry is None
        xyz = frame.cloud().xyz
        fields = np.load(ds.root / frame.entry.model_extra["fields"])
        for i in (0, 1, 1000, len(xyz) - 1):  # an independent decode of the raw bytes
            x, y, z, _, intensity, t_sec, t_nsec, laser = struct.unpack_from(
                "<4f f 2I H", data, 32 * i
            )
            assert tuple(xyz[i]) == (x, y, z)
            assert fields["intensity"][i] == intensity and fields["laser_id"][i] == laser
            assert (fields["time_sec"][i], fields["time_nsec"][i]) == (t_sec, t_nsec)


def test_listing_the_luminar_bag(luminar: Path) -> None:
    from rosbags.highlevel import AnyReader

    s = list_topics(luminar)
    assert s.format == "ros1" and s.messages == 15
    with AnyReader([luminar]) as reader:  # the messages' own stamps, read apart
        stamps = [t for _, t, _ in reader.messages()]
    assert len(stamps) == 15 and s.start_ns == min(stamps)
    # the span of the stamps (7.589 s); end_ns is rosbags' exclusive end, 1 ns past the last
    assert s.duration_s == pytest.approx((max(stamps) - min(stamps)) / 1e9, abs=1e-8)
    assert [(t.topic, t.msgtype, t.count) for t in s.topics] == [
        ("/base_pose_ground_truth", "nav_msgs/msg/Odometry", 5),
        ("/base_scan", "sensor_msgs/msg/LaserScan", 5),
        ("/luminar_pointcloud", "sensor_msgs/msg/PointCloud2", 5),
    ]


@pytest.mark.parametrize(
    ("fmt", "compressed", "encoding", "pad"),
    [
        ("ros1", False, "rgb8", 0),
        ("ros2-sqlite3", False, "bgr8", 6),
        ("ros2-mcap", True, "png", 0),
        ("mcap", False, "rgb8", 2),
    ],
)
def test_stereo_odometry_and_joints_round_trip(
    tmp_path: Path, fmt: str, compressed: bool, encoding: str, pad: int
) -> None:
    bag = tmp_path / f"rec{SUFFIX[fmt]}"
    written = write_stereo_bag(bag, fmt, compressed=compressed, encoding=encoding, pad=pad)  # type: ignore[arg-type]
    ds = ingest_bag(bag, tmp_path / "ds", params=FAST_STEREO)
    assert [f.entry.stamp_ns for f in ds.frames] == written.frame_stamps
    c = ds.calibration
    assert (c.width, c.height, c.baseline_m, c.grayscale) == (160, 120, pytest.approx(0.1), False)
    assert c.K[0, 0] == 200.0
    for frame, left, stamp in zip(ds.frames, written.lefts, written.frame_stamps, strict=True):
        # A rectified pair (no distortion, R = I) is written as recorded, pixel for pixel.
        np.testing.assert_array_equal(frame.left_image(), left)
        cloud = frame.cloud()
        assert len(cloud) > 0.5 * 160 * 120
        assert np.median(cloud.xyz[:, 2]) == pytest.approx(DEPTH_M, rel=0.01)
        odom = odom_pose(stamp + ODOM_OFFSET_NS)  # the nearest odometry message
        np.testing.assert_allclose(frame.pose, odom @ OPTICAL, atol=1e-9)
        np.testing.assert_allclose(frame.odometry, frame.pose)
    # The camera's -y (up in the image) is the world's +z: a stereo cloud's rough vertical.
    np.testing.assert_allclose(ds.frames[0].pose[:3, :3].T @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    js = ds.joint_states()
    assert js is not None and js.names == tuple(JOINTS)
    assert js.stamp_ns.tolist() == sorted(written.joint_stamps)
    row = js.stamp_ns.tolist().index(T0_NS + 50_000_001)  # the shoulder-only message
    assert np.isnan(js.position[row, 0]) and js.position[row, 1] == 9.0
    assert js.velocity[row, 1] == 1.5 and np.isnan(js.effort[row, 1])
    for k in (0, 3, len(js.stamp_ns) - 1):
        if k != row:
            np.testing.assert_allclose(js.position[k], joint_values(int(js.stamp_ns[k])))
    topics = ds.manifest.generator["source"]["topics"]  # type: ignore[index]
    suffix = "/compressed" if compressed else ""
    assert topics == {"left": LEFT + suffix, "right": RIGHT + suffix,
                      "left_info": "/stereo/left/camera_info",
                      "right_info": "/stereo/right/camera_info",
                      "odometry": "/odom", "joints": "/joint_states"}  # fmt: skip


def test_a_raw_pair_is_rectified_from_its_camera_info(tmp_path: Path) -> None:
    bag = tmp_path / "raw.bag"
    written = write_stereo_bag(bag, "ros1", frames=1, odometry=False, joints=False)
    with BagWriter(tmp_path / "distorted.bag", "ros1") as w:
        from rosbags.highlevel import AnyReader

        with AnyReader([bag]) as r:
            for c, t, raw in r.messages():
                msg = r.deserialize(raw, c.msgtype)
                if c.msgtype.endswith("CameraInfo"):
                    msg.D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
                w.write(c.topic, msg, t)
    ds = ingest_bag(tmp_path / "distorted.bag", tmp_path / "ds", params=FAST_STEREO)
    left = ds.frames[0].left_image()
    K = np.array(ds.calibration.K)
    mx, my = cv2.initUndistortRectifyMap(
        K, np.array([-0.2, 0.05, 0, 0, 0]), np.eye(3), K, (160, 120), cv2.CV_32FC1
    )
    np.testing.assert_array_equal(left, cv2.remap(written.lefts[0], mx, my, cv2.INTER_LINEAR))
    assert not np.array_equal(left, written.lefts[0])
    assert ds.frames[0].odometry is None and ds.manifest.joint_states is None


def test_clouds_in_an_optical_frame_turn_with_their_odometry(tmp_path: Path) -> None:
    bag = tmp_path / "depth"
    clouds = write_cloud_bag(bag, "ros2-sqlite3")
    ds = ingest_bag(bag, tmp_path / "ds")
    assert ds.manifest.sensor_frame == "camera_optical_frame" and len(ds.frames) == 3
    for i, (frame, xyz) in enumerate(zip(ds.frames, clouds, strict=True)):
        np.testing.assert_allclose(frame.cloud().xyz, xyz, atol=1e-7)
        np.testing.assert_allclose(
            frame.pose, odom_pose(T0_NS + i * 100_000_000 + ODOM_OFFSET_NS) @ OPTICAL, atol=1e-9
        )
    # The plane 1 m ahead of the camera is 1 m ahead of the robot: world x at the first frame.
    world = frame.cloud().transformed(ds.frames[0].pose).xyz
    assert world.shape[1] == 3 and np.isfinite(world).all()
    first = ds.frames[0].cloud().transformed(ds.frames[0].pose).xyz
    assert np.allclose(first[:, 0], odom_pose(T0_NS + ODOM_OFFSET_NS)[0, 3] + 1.0, atol=0.06)


def test_nan_points_and_stamps_backwards_are_warned_about_by_message(tmp_path: Path) -> None:
    bag = tmp_path / "rec.bag"
    write_stereo_bag(bag, "ros1", frames=4, backwards_at=2, joints=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = ingest_bag(bag, tmp_path / "ds", params=FAST_STEREO)
    texts = [str(w.message) for w in caught]
    assert any(f"topic {LEFT} message 2: its stamp" in t and "skipped" in t for t in texts), texts
    assert len(ds.frames) == 3
    # NaN points of a cloud: dropped, the message named.
    dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8],
                   "itemsize": 12})  # fmt: skip
    with BagWriter(tmp_path / "nan.mcap", "mcap") as w:
        for i in range(2):
            pts = np.zeros(10, dt)
            pts["z"] = 1.0
            pts["x"][:3] = np.nan
            w.write("/points", w.pointcloud2(pts, T0_NS + i, "lidar"), T0_NS + i)
    with pytest.warns(NonFinitePointsWarning, match=r"topic /points message \d: dropped 3 of 10"):
        ds = ingest_bag(tmp_path / "nan.mcap", tmp_path / "nan")
    assert [len(f.cloud()) for f in ds.frames] == [7, 7]


def _leftovers(parent: Path, name: str) -> list[Path]:
    return [p for p in parent.iterdir() if p.name.startswith((name, f".{name}."))]


def test_bad_recordings_give_one_line_errors_and_leave_nothing(
    luminar: Path, tmp_path: Path
) -> None:
    data = luminar.read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 2])
    damaged = bytearray(data)
    damaged[1_500_000:1_500_400] = b"\xab" * 400
    (tmp_path / "damaged.bag").write_bytes(bytes(damaged))
    (tmp_path / "text.bag").write_text("not a bag at all\n")
    (tmp_path / "empty.mcap").write_bytes(b"")
    cases = [
        (tmp_path / "cut.bag", {}, "cut.bag: not readable as a ROS 1 bag"),
        (tmp_path / "damaged.bag", {}, "damaged.bag: damaged or truncated"),
        (tmp_path / "text.bag", {}, "text.bag: not a ROS 1 bag"),
        (tmp_path / "empty.mcap", {}, "empty.mcap: is empty, not an MCAP file"),
        (tmp_path / "none.bag", {}, "none.bag: no such file"),
        (luminar, {"cloud": "/nope"}, "no topic /nope; the bag has: /base_pose_ground_truth"),
        (luminar, {"cloud": "/base_scan"}, "sensor_msgs/msg/LaserScan, which cannot be a cloud"),
        (luminar, {"odometry": "/luminar_pointcloud"}, "which cannot be odometry"),
        (luminar, {"left": "/luminar_pointcloud"}, "needs both --left-topic and --right-topic"),
    ]
    for bag, topics, needle in cases:
        with pytest.raises(StalkbotError) as err:
            ingest_bag(bag, tmp_path / "out", IngestTopics(**topics))
        assert needle in str(err.value) and "\n" not in str(err.value), (bag, str(err.value))
        # The error crosses from a server's worker process back to the server intact.
        again = pickle.loads(pickle.dumps(err.value))
        assert type(again) is type(err.value) and str(again) == str(err.value)
        assert _leftovers(tmp_path, "out") == []


def test_images_that_disagree_with_their_camera_info(tmp_path: Path) -> None:
    bag = tmp_path / "rec"
    write_stereo_bag(bag, "ros2-mcap", frames=2, info_size=(320, 240), joints=False)
    with pytest.raises(InputFileError, match=rf"topic {LEFT} message 0: the image is 160x120 but "
                       r"its CameraInfo \(/stereo/left/camera_info\) says 320x240"):  # fmt: skip
        ingest_bag(bag, tmp_path / "ds", params=FAST_STEREO)
    assert _leftovers(tmp_path, "ds") == []


def test_unknown_definitions_and_choosing_among_topics(tmp_path: Path) -> None:
    """A ROS 2 bag that keeps no definitions (as older ones) with a custom type besides two
    clouds: the custom topic is listed as undecodable, a cloud topic must be chosen."""
    from rosbags.typesys import get_types_from_msg

    bag = tmp_path / "old"
    dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8],
                   "itemsize": 12})  # fmt: skip
    with BagWriter(bag, "ros2-sqlite3") as w:
        w.typestore.register(get_types_from_msg("float64 value", "acme_msgs/msg/Reading"))
        for i in range(2):
            pts = np.ones(5, dt)
            for topic in ("/front/points", "/rear/points"):
                w.write(topic, w.pointcloud2(pts, T0_NS + i, "lidar"), T0_NS + i)
            w.write("/acme", w.types["acme_msgs/msg/Reading"](value=1.0), T0_NS + i)
    with sqlite3.connect(next(bag.glob("*.db3"))) as db:
        db.execute("DELETE FROM message_definitions")
    s = list_topics(bag)
    assert {t.topic: t.defined for t in s.topics} == {
        "/acme": False, "/front/points": True, "/rear/points": True}  # fmt: skip
    with pytest.raises(StalkbotError, match=r"2 PointCloud2 topics: /front/points, /rear/points; "
                       "choose one with --cloud-topic"):  # fmt: skip
        ingest_bag(bag, tmp_path / "ds")
    with pytest.raises(StalkbotError, match="acme_msgs/msg/Reading, which cannot be a cloud"):
        ingest_bag(bag, tmp_path / "ds", IngestTopics(cloud="/acme"))
    ds = ingest_bag(bag, tmp_path / "ds", IngestTopics(cloud="/rear/points"))
    assert len(ds.frames) == 2 and len(ds.frames[0].cloud()) == 5
    assert json.loads((ds.root / "manifest.json").read_text())["generator"]["source"]["format"] == (
        "ros2"
    )


def test_an_existing_output_is_refused_before_anything_is_read(
    luminar: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(StalkbotError, match="already exists"):
        ingest_bag(luminar, out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    shutil.rmtree(out)
    with pytest.warns(RecordingWarning, match="another clock"):
        ds = ingest_bag(luminar, out, params=IngestParams(max_frames=2, max_range_m=30.0))
    assert len(ds.frames) == 2
    assert all(np.linalg.norm(f.cloud().xyz, axis=1).max() <= 30.0 for f in ds.frames)
    assert load_dataset(out).frames[1].entry.model_extra["points"] == len(ds.frames[1].cloud())


def test_a_frame_odometry_cannot_place_is_dropped_and_the_rest_renumbered(tmp_path: Path) -> None:
    dt = np.dtype({"names": ["x", "y", "z", "i"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12],
                   "itemsize": 16})  # fmt: skip
    with BagWriter(tmp_path / "gap.bag", "ros1") as w:
        for k in range(4):
            t = T0_NS + k * 100_000_000
            pts = np.zeros(3, dt)
            pts["x"], pts["i"] = k, k
            w.write("/points", w.pointcloud2(pts, t, "lidar"), t)
            if k != 1:  # odometry has a gap at frame 1
                w.write("/odom", w.odometry(odom_pose(t), t + 1), t + 1)
    with pytest.warns(RecordingWarning, match=r"topic /points message 1: no /odom message within"):
        ds = ingest_bag(tmp_path / "gap.bag", tmp_path / "ds")
    assert [f.entry.stamp_ns for f in ds.frames] == [T0_NS + k * 100_000_000 for k in (0, 2, 3)]
    assert sorted(p.name for p in (ds.root / "frames").iterdir()) == [
        f"{i:04d}_{kind}" for i in range(3) for kind in ("cloud.ply", "fields.npz")
    ]
    for frame, k in zip(ds.frames, (0, 2, 3), strict=True):
        assert frame.entry.cloud == f"frames/{frame.index:04d}_cloud.ply"
        assert (frame.cloud().xyz[:, 0] == k).all()
        assert (np.load(ds.root / frame.entry.model_extra["fields"])["i"] == k).all()
        np.testing.assert_allclose(frame.pose, odom_pose(T0_NS + k * 100_000_000))
