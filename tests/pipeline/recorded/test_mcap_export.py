"""The MCAP export read back with the ``mcap`` reader: topics, schemas and encodings, message
counts, one cloud's points decoded through the file's own protobuf schema against the dataset's
cloud, the poses, the cylinders' geometry, joint states and force traces in time; frames
without stamps on a synthetic clock; bad input and failures leave no file (or the old one)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_support import JOINTS, T0_NS, cloud_points, make_dataset, random_rotation, read_back

from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken
from pipeline.recorded.foxglove_messages import quaternion, quaternion_z_to
from pipeline.recorded.mcap_export import write_mcap
from pipeline.recorded.mcap_inputs import ForceTrace, LabelMark
from pipeline.recorded.params import McapParams
from pipeline.results import DetectionResult, GraspPoint, Stalk
from pipeline.twin.dataset import (
    MANIFEST,
    TwinDataset,
)

RESULT = DetectionResult(
    pipeline="grasp",
    stalks=[
        Stalk(base=(0.0, 0.3, 1.0), top=(0.02, -0.4, 1.05), radius=0.006, score=5),
        Stalk(base=(0.2, 0.3, 1.1), top=(0.2, -0.3, 1.1)),  # no radius
    ],
    grasp_points=[
        GraspPoint(position=(0.01, 0.0, 1.02), stalk=0, reachable=True),
        GraspPoint(position=(0.2, 0.0, 1.1), stalk=1, reachable=False),
        GraspPoint(position=(0.0, -0.2, 1.0)),
    ],
    target=0,
)
LABELS = [
    LabelMark((0.0, 0.3, 1.0), (0.0, -0.4, 1.0), 0.007, 11),
    LabelMark((0.1, 0.3, 1.2), (0.1, -0.4, 1.2), 0.005, 12, "proposed", frame=1),
]
TRACES = [
    ForceTrace(21, [0.5, 8.0, 30.0, 2.0], [0.0, 0.1, 0.2, 0.3], T0_NS + 5_000_000_000, 11, 30.0),
    ForceTrace(22, [1.0, 4.0], [0.05, 0.15], None, 12, 4.0, 0.011, "ok"),  # placed after frames
    ForceTrace(23, peak_force_n=55.0, diameter_m=0.012),  # manual: no trace
]


def _vec(d: dict[str, Any], keys: str = "xyz") -> np.ndarray:
    return np.array([d.get(k, 0.0) for k in keys])  # proto3 leaves zero fields out


def _matrix(q: dict[str, Any]) -> np.ndarray:
    x, y, z, w = (q.get(k, 0.0) for k in "xyzw")
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[TwinDataset, Path]:
    root = tmp_path_factory.mktemp("mcap")
    ds = make_dataset(root / "ds")
    out = root / "run.mcap"
    summary = write_mcap(out, ds, RESULT, labels=LABELS, traces=TRACES, metadata={"run_id": "7"})
    assert summary.path == out and summary.size_bytes == out.stat().st_size
    return ds, out


def test_topics_schemas_encodings_and_counts(exported: tuple[TwinDataset, Path]) -> None:
    _, out = exported
    back = read_back(out)
    assert back.topics() == {
        "/tf": ("foxglove.FrameTransforms", "protobuf", 3),
        "/stalkbot/cloud": ("foxglove.PointCloud", "protobuf", 3),
        "/stalkbot/detections": ("foxglove.SceneUpdate", "protobuf", 1),
        "/stalkbot/grasp_points": ("foxglove.SceneUpdate", "protobuf", 1),
        "/stalkbot/labels": ("foxglove.SceneUpdate", "protobuf", 1),
        "/stalkbot/joint_states": ("foxglove.JointStates", "protobuf", 6),
        "/stalkbot/force": ("stalkbot.ForceSample", "json", 6),
        "/stalkbot/readings": ("stalkbot.Reading", "json", 3),
    }
    for channel in back.summary.channels.values():
        schema = back.summary.schemas[channel.schema_id]
        json_channel = channel.message_encoding == "json"
        assert schema.encoding == ("jsonschema" if json_channel else "protobuf")
        if json_channel:  # a JSON schema Foxglove's plots read the fields of
            assert json.loads(schema.data)["properties"]
    meta = back.metadata["stalkbot"]
    assert meta["run_id"] == "7" and meta["pipeline"] == "grasp"
    assert meta["result_frame"] == "camera_0"


def test_a_cloud_decodes_to_the_dataset_s_points(exported: tuple[TwinDataset, Path]) -> None:
    ds, out = exported
    clouds = read_back(out).decoded("/stalkbot/cloud")
    assert [t for t, _ in clouds] == [f.entry.stamp_ns for f in ds.frames]
    log_time, msg = clouds[1]
    assert msg["frame_id"] == "camera_1"
    assert msg["timestamp"]["seconds"] * 10**9 + msg["timestamp"]["nanos"] == log_time
    fields = {f["name"]: (f.get("offset", 0), f["type"]) for f in msg["fields"]}
    assert fields == {
        "x": (0, 7), "y": (4, 7), "z": (8, 7),  # FLOAT32
        "red": (12, 1), "green": (13, 1), "blue": (14, 1), "alpha": (15, 1),  # UINT8
    }  # fmt: skip
    assert msg["point_stride"] == 16
    points = cloud_points(msg)
    cloud = ds.frames[1].cloud()
    assert len(points) == len(cloud) == 450
    xyz = np.column_stack([points["x"], points["y"], points["z"]])
    np.testing.assert_allclose(xyz, cloud.xyz, rtol=0, atol=2e-7)
    rgb = np.column_stack([points["red"], points["green"], points["blue"]])
    assert cloud.rgb is not None and np.array_equal(rgb, cloud.rgb)
    assert (points["alpha"] == 255).all()


def test_poses_and_scene_geometry(exported: tuple[TwinDataset, Path]) -> None:
    ds, out = exported
    back = read_back(out)
    for f, (_, tf) in zip(ds.frames, back.decoded("/tf"), strict=True):
        (t,) = tf["transforms"]
        assert (t["parent_frame_id"], t["child_frame_id"]) == ("world", f"camera_{f.index}")
        np.testing.assert_allclose(_vec(t["translation"]), f.pose[:3, 3], atol=1e-12)
        np.testing.assert_allclose(_matrix(t["rotation"]), f.pose[:3, :3], atol=1e-12)

    ((t0, detections),) = back.decoded("/stalkbot/detections")
    assert t0 == ds.frames[0].entry.stamp_ns  # shown from the first frame on
    stalks = {e["id"]: e for e in detections["entities"]}
    assert set(stalks) == {"stalk-0", "stalk-1"}
    s0 = stalks["stalk-0"]
    assert s0["frame_id"] == "camera_0"
    (cyl,) = s0["cylinders"]
    base, top = np.array(RESULT.stalks[0].base), np.array(RESULT.stalks[0].top)
    np.testing.assert_allclose(_vec(cyl["pose"]["position"]), (base + top) / 2, atol=1e-12)
    axis = _matrix(cyl["pose"]["orientation"]) @ [0, 0, 1]
    np.testing.assert_allclose(axis, (top - base) / np.linalg.norm(top - base), atol=1e-12)
    size = _vec(cyl["size"])
    np.testing.assert_allclose(size, [0.012, 0.012, np.linalg.norm(top - base)], atol=1e-12)
    assert cyl["bottom_scale"] == cyl["top_scale"] == 1.0  # a cylinder, not a cone
    (line,) = s0["lines"]
    np.testing.assert_allclose([_vec(p) for p in line["points"]], [base, top], atol=1e-12)
    meta = {kv["key"]: kv["value"] for kv in s0["metadata"]}
    assert meta["target"] == "True" and meta["radius_m"] == "0.006"
    unknown = stalks["stalk-1"]["cylinders"][0]
    assert _vec(unknown["size"])[0] == pytest.approx(2 * McapParams().radius_unknown_m)

    ((_, grasps),) = back.decoded("/stalkbot/grasp_points")
    assert [e["id"] for e in grasps["entities"]] == ["grasp-0", "grasp-1", "grasp-2"]
    centres = [_vec(e["spheres"][0]["pose"]["position"]) for e in grasps["entities"]]
    np.testing.assert_allclose(centres, [g.position for g in RESULT.grasp_points], atol=1e-12)

    ((_, labels),) = back.decoded("/stalkbot/labels")
    frames = {e["id"]: e["frame_id"] for e in labels["entities"]}
    assert frames == {"label-11": "camera_0", "label-12": "camera_1"}


def test_joint_states_and_force_traces_in_time(exported: tuple[TwinDataset, Path]) -> None:
    ds, out = exported
    back = read_back(out)
    js = ds.joint_states()
    assert js is not None
    joints = back.decoded("/stalkbot/joint_states")
    assert [t for t, _ in joints] == js.stamp_ns.tolist()
    third = joints[2][1]["joints"]
    assert [j["name"] for j in third] == list(JOINTS)
    assert third[0]["position"] == pytest.approx(js.position[2, 0])
    assert "velocity" not in third[1]  # NaN: not given
    assert third[2]["velocity"] == pytest.approx(js.velocity[2, 2])

    force = back.decoded("/stalkbot/force")
    first = [(t, f) for t, f in force if f["reading_id"] == 21]
    assert [f["force_n"] for _, f in first] == [0.5, 8.0, 30.0, 2.0]
    assert [t - T0_NS for t, _ in first] == [5_000_000_000 + k * 100_000_000 for k in range(4)]
    placed = [t for t, f in force if f["reading_id"] == 22]
    last_frame = max(f.entry.stamp_ns or 0 for f in ds.frames)
    assert placed[0] == last_frame + 100_000_000 and placed[1] - placed[0] == 100_000_000
    readings = [r for _, r in back.decoded("/stalkbot/readings")]
    manual = next(r for r in readings if r["reading_id"] == 23)
    assert manual == {
        "reading_id": 23, "label_id": None, "peak_force_n": 55.0, "diameter_m": 0.012,
        "outcome": None, "samples": 0,
    }  # fmt: skip
    # written in time order, so a reader that streams the file meets them in order
    with out.open("rb") as f:
        times = [m.log_time for *_, m in make_reader(f).iter_messages(log_time_order=False)]
    assert times == sorted(times)


def test_an_automated_reading_brings_the_arms_joint_states_in_time(tmp_path: Path) -> None:
    from pipeline.twin.dataset import JointStates

    ds = make_dataset(tmp_path / "ds", joints=False)
    # the routine's clock: joints from 10.0 s every 0.5 s, the needle's force from 10.5 s
    t_s = np.array([10.0, 10.5, 11.0, 11.5])
    q = np.array([[0.6, 0.1, 0.2], [0.6, 0.2, 0.3], [0.6, 0.2, 0.3], [0.5, 0.1, 0.2]])
    nan = np.full_like(q, np.nan)
    joints = JointStates((t_s * 1e9).astype(np.int64), ("stage_z", "theta1", "theta2"), q,
                         nan, nan)  # fmt: skip
    start = T0_NS + 7_000_000_000
    trace = ForceTrace(31, [5.0, 60.0, 3.0], [10.5, 10.75, 11.0], start, 11, 60.0, joints=joints)
    out = tmp_path / "session.mcap"
    summary = write_mcap(out, ds, RESULT, traces=[trace])
    assert summary.messages["/stalkbot/joint_states"] == 4
    back = read_back(out)
    got = back.decoded("/stalkbot/joint_states")
    assert [t - start for t, _ in got] == [0, 500_000_000, 1_000_000_000, 1_500_000_000]
    assert [j["position"] for j in got[1][1]["joints"]] == pytest.approx([0.6, 0.2, 0.3])
    # the force samples on the same clock: the needle began 0.5 s into the routine
    force = [t - start for t, _ in back.decoded("/stalkbot/force")]
    assert force == [500_000_000, 750_000_000, 1_000_000_000]


def test_frames_without_stamps_play_on_a_synthetic_clock(tmp_path: Path) -> None:
    ds = make_dataset(tmp_path / "ds", stamps=False, joints=False)
    out = tmp_path / "twin.mcap"
    summary = write_mcap(out, ds, None, start_ns=T0_NS, params=McapParams(compression="zstd"))
    assert summary.messages == {"/tf": 3, "/stalkbot/cloud": 3}
    clouds = [t for t, _ in read_back(out).decoded("/stalkbot/cloud")]
    assert clouds == [T0_NS, T0_NS + 100_000_000, T0_NS + 200_000_000]


def test_no_channel_outlives_its_export(tmp_path: Path) -> None:
    import foxglove.channel

    ds = make_dataset(tmp_path / "ds", joints=False)
    before = dict(foxglove.channel._channels_by_id)
    write_mcap(tmp_path / "a.mcap", ds, RESULT, traces=TRACES)
    write_mcap(tmp_path / "b.mcap", ds, RESULT, traces=TRACES)  # same topics again: no clash
    assert foxglove.channel._channels_by_id == before


def _left(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != "ds")


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"result_frame": 9}, "the result's frame 9 is not one of the frames [0, 1, 2]"),
        ({"labels": [LabelMark((0, 0, 0), (0, 0, 1), 0.01, 1, frame=5)]}, "a label's frame 5"),
        ({"traces": [ForceTrace(3, [1.0, 2.0], [0.0])]}, "2 forces and 1 times"),
        ({"traces": [ForceTrace(4, [math.nan], [0.0])]}, "NaN"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    tmp_path: Path, kwargs: dict[str, Any], words: str
) -> None:
    ds = make_dataset(tmp_path / "ds", joints=False)
    with pytest.raises(StalkbotError) as caught:
        write_mcap(tmp_path / "out.mcap", ds, RESULT, **kwargs)
    assert words in str(caught.value) and "\n" not in str(caught.value)
    assert _left(tmp_path) == []


def test_bad_output_paths_are_one_line_errors(tmp_path: Path) -> None:
    ds = make_dataset(tmp_path / "ds", joints=False)
    cases = [
        (tmp_path / "no" / "such" / "dir" / "x.mcap", "does not exist"),
        (tmp_path, "is a directory"),
        (tmp_path / "ds" / MANIFEST / "x.mcap", "does not exist"),  # under a file
    ]
    for out, words in cases:
        with pytest.raises(StalkbotError, match=words) as caught:
            write_mcap(out, ds)
        assert "\n" not in str(caught.value)
    assert _left(tmp_path) == []


def test_a_failure_mid_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    ds = make_dataset(tmp_path / "ds", joints=False)
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"the previous export")
    cancel = CancelToken()

    def progress(fraction: float, message: str) -> None:
        cancel.cancel()  # after the first frame is written

    with pytest.raises(Cancelled):
        write_mcap(out, ds, RESULT, progress=progress, cancel=cancel)
    assert out.read_bytes() == b"the previous export"
    assert _left(tmp_path) == ["keep.mcap"]


def test_quaternions_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        R = random_rotation(rng)
        x, y, z, w = quaternion(R)
        np.testing.assert_allclose(_matrix({"x": x, "y": y, "z": z, "w": w}), R, atol=1e-12)
        d = rng.normal(size=3)
        x, y, z, w = quaternion_z_to(d)
        turned = _matrix({"x": x, "y": y, "z": z, "w": w}) @ [0, 0, 1]
        np.testing.assert_allclose(turned, d / np.linalg.norm(d), atol=1e-12)
    x, y, z, w = quaternion_z_to(np.array([0.0, 0.0, -2.0]))
    np.testing.assert_allclose(_matrix({"x": x, "y": y, "z": z, "w": w}) @ [0, 0, 1], [0, 0, -1])
