"""``stalkbot ingest``, ``stalkbot detect stalks DATASET`` on what it wrote, and
``stalkbot bench ingest``, end to end (subprocess): the real Luminar bag, and a lidar's view of a
synthetic stalk row written as a ROS 1 bag with rosbags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_cli_stalks import VERTICAL, scene

from pipeline.recorded.writer import BagWriter
from pipeline.results import DetectionResult
from pipeline.twin.dataset import load_dataset

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
LUMINAR_POINTS = [35707, 36055, 36267, 36457, 36336]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*STALKBOT, *args], capture_output=True, text=True, timeout=300, check=False
    )


@pytest.fixture(scope="module")
def luminar(shared_data: Path) -> Path:
    return shared_data / "rosbag_luminar" / "test.bag"


def test_ingest_list_shows_topics_types_counts_and_span(luminar: Path) -> None:
    proc = run("ingest", "--list", str(luminar))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("test.bag: a ROS 1 bag, 15 messages, 7.589 s (1604515190.231")
    rows = [ln.split() for ln in lines[1:]]
    assert rows == [
        ["/base_pose_ground_truth", "nav_msgs/msg/Odometry", "5"],
        ["/base_scan", "sensor_msgs/msg/LaserScan", "5"],
        ["/luminar_pointcloud", "sensor_msgs/msg/PointCloud2", "5"],
    ]


def test_ingest_then_detect_stalks_on_the_dataset(luminar: Path, tmp_path: Path) -> None:
    out = tmp_path / "full"
    proc = run("ingest", str(luminar), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["frames"] == 5 and summary["points"] == sum(LUMINAR_POINTS)
    assert summary["out"] == str(out) and summary["warnings"] == 1 and not summary["stereo"]
    # Warnings: one line each, naming what they are about.
    assert proc.stderr.splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith("warning: odometry topic /base_pose_ground_truth")
    assert [len(f.cloud()) for f in load_dataset(out).frames] == LUMINAR_POINTS
    proc = run("twin", "info", str(out))
    assert proc.returncode == 0 and "no stereo images; clouds in 'luminar_lidar'" in proc.stdout

    # A road seen 200 m wide is no stalk row: crop to the 30 m around the lidar for pipeline B.
    near = tmp_path / "near"
    proc = run("ingest", str(luminar), "--out", str(near), "--max-range", "30",
               "--odometry-topic", "none")  # fmt: skip
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert json.loads(proc.stdout)["warnings"] == 0
    result_path = tmp_path / "stalks.json"
    proc = run("detect", "stalks", str(near), "--json", str(result_path))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    points = sum(len(f.cloud()) for f in load_dataset(near).frames)
    assert summary["frames"] == 5 and summary["points"] == points
    result = DetectionResult.read(result_path)
    assert result.pipeline == "stalks" and {"load", "stitch"} <= set(result.timings_s)


def test_user_errors_are_one_line_with_exit_1(luminar: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.bag"
    cut.write_bytes(luminar.read_bytes()[:100_000])
    cases = [
        (["ingest", str(luminar), "--out", str(tmp_path / "a"), "--cloud-topic", "/x"],
         "no topic /x; the bag has:"),
        (["ingest", str(luminar), "--out", str(tmp_path / "a"), "--cloud-topic", "/base_scan"],
         "cannot be a cloud"),
        (["ingest", str(cut), "--out", str(tmp_path / "a")], "not readable as a ROS 1 bag"),
        (["ingest", "--list", str(tmp_path / "nothing.mcap")], "no such file"),
        (["ingest", str(luminar)], "give --out DATASET"),
        (["ingest", str(luminar), "--out", str(tmp_path / "a"), "--tolerance", "0"],
         "--sync-tolerance-s"),
    ]  # fmt: skip
    for args, needle in cases:
        proc = run(*args)
        assert proc.returncode == 1, (args, proc.stderr)
        assert proc.stderr.startswith("error:") and needle in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
        assert not (tmp_path / "a").exists()


def test_bench_ingest_prints_its_figures(tmp_path: Path) -> None:
    figures = tmp_path / "bench.json"
    args = ["--frames", "2", "--points", "20000", "--runs", "1", "--formats", "ros1,mcap"]
    proc = run("bench", "ingest", *args, "--folder", str(tmp_path), "--json", str(figures))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ros1          2 frames x 20,000 points: 1 MB of PointCloud2")
    assert "target >= 50 MB/s" in proc.stdout
    data = json.loads(figures.read_text())
    assert set(data["formats"]) == {"ros1", "mcap"}
    assert data["formats"]["mcap"]["pointcloud2_mb"] == 1.3
    assert data["formats"]["ros1"]["frames"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]  # the recordings are gone


def test_stalks_recorded_by_a_lidar_are_found_from_the_bag(tmp_path: Path) -> None:
    """Three stalks and brown ground (test_cli_stalks' scene) seen by a lidar from two poses
    0.1 m apart, written as a ROS 1 bag with odometry: ingest, then pipeline B on the dataset
    finds the stalks where they stand, in the first frame."""
    world = scene(np.random.default_rng(3))
    dt = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": ["<f4", "<f4", "<f4", "<u4"],
                   "offsets": [0, 4, 8, 16], "itemsize": 20})  # fmt: skip
    t0 = 1_700_000_000_000_000_000
    with BagWriter(tmp_path / "row.bag", "ros1") as w:
        for i in range(2):
            pose = np.eye(4)
            pose[:3, 3] = (-0.3 + 0.1 * i, -0.6, 0.0)  # the lidar beside the row
            local = world.transformed(np.linalg.inv(pose))
            pts = np.zeros(len(local), dt)
            pts["x"], pts["y"], pts["z"] = local.xyz.T
            assert local.rgb is not None
            r, g, b = local.rgb.astype(np.uint32).T
            pts["rgb"] = (r << 16) | (g << 8) | b
            t = t0 + i * 100_000_000
            w.write("/odom", w.odometry(pose, t + 1_000_000), t + 1_000_000)
            w.write("/lidar/points", w.pointcloud2(pts, t, "lidar"), t)
    proc = run("ingest", str(tmp_path / "row.bag"), "--out", str(tmp_path / "ds"))
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert json.loads(proc.stdout)["odometry"] is True
    proc = run("detect", "stalks", str(tmp_path / "ds"), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["stalks"] == 3
    bases = np.array([s.base for s in DetectionResult.read(tmp_path / "r.json").stalks])
    true = np.array([(x + 0.3, y + 0.6, 0.0) for x, y in VERTICAL])  # in the first frame
    assert (np.linalg.norm(bases[:, None] - true[None], axis=2).min(axis=0) < 0.02).all()
