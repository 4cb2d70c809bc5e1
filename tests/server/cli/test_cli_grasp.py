"""``stalkbot detect grasp`` end to end (subprocess): result JSON, empty results, user errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cloud import PointCloud, write_cloud
from pipeline.grasp.params import GraspCheckParams
from pipeline.results import DetectionResult

# Every test here starts the CLI in a subprocess (a few seconds each for the imports).
pytestmark = pytest.mark.slow

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*STALKBOT, *args], capture_output=True, text=True, timeout=300, check=False
    )


def stalk_cloud(seed: int = 0) -> PointCloud:
    """Two bright vertical stalks 0.35 m in front of an OpenCV camera, a dimmer sloping leaf,
    dark clutter behind."""
    rng = np.random.default_rng(seed)
    parts, cols = [], []
    for x in (-0.06, 0.08):
        th = rng.uniform(-np.pi / 2 - 1.2, -np.pi / 2 + 1.2, 8000)
        h = rng.uniform(-0.15, 0.15, 8000)
        parts.append(np.column_stack([x + 0.012 * np.cos(th), h, 0.35 + 0.012 * np.sin(th)]))
        cols.append(np.tile([150, 190, 90], (8000, 1)))
    a, b = rng.uniform(0, 0.1, 4000), rng.uniform(0, 0.04, 4000)
    parts.append(np.array([0.0, 0.0, 0.32]) + a[:, None] * [0.0, 0.6, 0.8] + b[:, None] * [1, 0, 0])
    cols.append(np.tile([80, 95, 45], (4000, 1)))
    parts.append(rng.uniform([-0.3, -0.15, 0.5], [0.3, 0.15, 0.9], (5000, 3)))
    cols.append(rng.integers(0, 50, (5000, 3)))
    return PointCloud(np.concatenate(parts), np.concatenate(cols).astype(np.uint8))


@pytest.fixture
def cloud_file(tmp_path: Path) -> Path:
    return write_cloud(stalk_cloud(), tmp_path / "cloud.ply")


def test_detect_grasp_writes_result_json(cloud_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    proc = run("detect", "grasp", str(cloud_file), "--json", str(out), "--preset", "thesis")
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    assert res.pipeline == "grasp" and res.reason is None
    xs = np.array([g.position[0] for g in res.grasp_points])
    assert len(xs) >= 2
    assert np.all(np.minimum(np.abs(xs + 0.06), np.abs(xs - 0.08)) < 0.012)
    assert {g.stalk for g in res.grasp_points} == {0, 1} and len(res.stalks) == 2
    assert res.params["color_min_rgb"] == [70, 80, 40]
    assert {"load", "normals", "slices"} <= res.timings_s.keys()


def test_detect_grasp_checks_every_grasp_point_and_warns_on_a_cloud_without_colour(
    tmp_path: Path,
) -> None:
    cloud = stalk_cloud()
    coloured = write_cloud(cloud, tmp_path / "coloured.ply")
    out = tmp_path / "tuned.json"
    proc = run("detect", "grasp", str(coloured), "--json", str(out), "--up", "0,-1,0")
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    # every grasp point went through the check: the kept ones at or above its minimum
    # confidence, each dropped one with its reason (one below the minimum says so)
    least = GraspCheckParams().min_confidence
    assert res.grasp_points and all(g.confidence >= least for g in res.grasp_points)  # type: ignore[operator]
    for d in res.model_extra.get("dropped_grasp_points", []):
        assert d["reason"] and (d["confidence"] >= least or "below" in d["reason"]), d
    bare = write_cloud(PointCloud(cloud.xyz), tmp_path / "bare.ply")
    proc = run("detect", "grasp", str(bare), "--json", str(tmp_path / "bare.json"),
               "--up", "0,-1,0")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "warning: the cloud has no colour" in proc.stderr and "Traceback" not in proc.stderr


def test_detect_grasp_reach_sphere_flags_and_prunes(cloud_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    proc = run(
        "detect", "grasp", str(cloud_file), "--json", str(out), "--up", "0,-1,0",
        "--reach-center", "0.08,0,0.35", "--reach-radius", "0.1",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    assert res.grasp_points and all(g.reachable for g in res.grasp_points)
    assert all(abs(g.position[0] - 0.08) < 0.012 for g in res.grasp_points)


def test_everything_pruned_is_an_empty_result_not_an_error(
    cloud_file: Path, tmp_path: Path
) -> None:
    out = tmp_path / "result.json"
    proc = run(
        "detect", "grasp", str(cloud_file), "--json", str(out),
        "--reach-center", "5,5,5", "--reach-radius", "0.2",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    assert res.grasp_points == [] and "outside the arm's reach" in (res.reason or "")
    assert "outside the arm's reach" in proc.stdout


def test_frames_with_odometry_are_stitched(tmp_path: Path) -> None:
    # Three views of the same scene from a camera moving 5 cm to its right each time; the
    # result is in the first camera's frame, where the scene was made.
    paths, poses = [], []
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        frame = stalk_cloud(seed=i).transformed(np.linalg.inv(pose))
        paths.append(str(write_cloud(frame, tmp_path / f"{i}.ply")))
        poses.append(pose.tolist())
    (tmp_path / "odo.json").write_text(json.dumps(poses))
    out = tmp_path / "result.json"
    proc = run(
        "detect", "grasp", "--frames", *paths, "--odometry", str(tmp_path / "odo.json"),
        "--up", "0,-1,0", "--json", str(out), "--preset", "thesis",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    xs = np.array([g.position[0] for g in res.grasp_points])
    assert len(xs) >= 2
    assert np.all(np.minimum(np.abs(xs + 0.06), np.abs(xs - 0.08)) < 0.015)
    assert "stitch" in res.timings_s


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--up", "0,0"], "--up must be three numbers"),
        (["--reach-center", "0,0,0"], "both --reach-center and --reach-radius"),
        (["--preset", "fast"], "unknown grasp parameter preset"),
        (["--frames"], "--frames needs --odometry"),
    ],
)
def test_user_errors_are_one_line(
    cloud_file: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    proc = run("detect", "grasp", str(cloud_file), "--json", str(tmp_path / "r.json"), *args)
    assert proc.returncode == 1
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


def test_missing_cloud_and_bad_params_file(tmp_path: Path) -> None:
    proc = run("detect", "grasp", str(tmp_path / "nope.ply"), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 1 and "no such file" in proc.stderr
    bad = tmp_path / "params.json"
    bad.write_text(json.dumps({"noise_factor": 100, "hotspot_factor": 200}))
    cloud = write_cloud(stalk_cloud(), tmp_path / "c.ply")
    proc = run("detect", "grasp", str(cloud), "--json", str(tmp_path / "r.json"),
               "--params", str(bad))  # fmt: skip
    assert proc.returncode == 1 and "not grasp parameters" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_arm_ik_reach_from_the_mast(tmp_path: Path) -> None:
    # One stalk 0.35 m from the mast camera (within the arm's 0.62 m), one 0.9 m away (not).
    near = stalk_cloud(seed=1)
    far = PointCloud(near.xyz + np.array([0.0, 0.0, 0.55]), near.rgb)
    keep_far = far.xyz[:, 0] > 0.0  # only the stalk at x = 0.08, moved back
    cloud = PointCloud.concatenate([near.select(near.xyz[:, 0] < 0.0), far.select(keep_far)])
    path = write_cloud(cloud, tmp_path / "c.ply")
    out = tmp_path / "r.json"
    proc = run("detect", "grasp", str(path), "--json", str(out), "--arm-ik", "--preset", "thesis")
    assert proc.returncode == 0, proc.stderr
    res = DetectionResult.read(out)
    assert res.grasp_points and all(g.reachable for g in res.grasp_points)
    assert all(g.position[2] < 0.5 for g in res.grasp_points)
    assert res.model_extra["counts"]["reach"] < len(cloud)


def test_bench_grasp_reports_each_variant_and_split(tmp_path: Path) -> None:
    out = tmp_path / "figures.json"
    data = str(tmp_path / "data")
    proc = run("bench", "grasp", "--scenes", "1", "--seed", "1000", "--train-scenes", "1",
               "--train-seed", "1", "--variant", "baseline", "--variant", "leaves", "--frames",
               "3", "--scale", "0.3", "--data-dir", data, "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("baseline train seed 1: ") and "stalks covered" in proc.stdout
    figures = json.loads(out.read_text())
    assert figures["preset"] == "tuned"
    groups = figures["groups"]
    assert set(groups) == {"baseline/train", "baseline/held_out", "leaves/train",
                           "leaves/held_out"}  # fmt: skip
    for key, g in groups.items():
        assert g["scenes"] == 1 and g["seeds"] == ([1, 1] if "train" in key else [1000, 1000])
        assert g["grasp_points"] > 0 and g["grasp_points"] >= g["wrong"] >= 0
        assert g["precision"] == (g["grasp_points"] - g["wrong"]) / g["grasp_points"]
        assert g["covered_stalks"] <= g["reachable_visible_stalks"]
        assert g["coverage"] == g["covered_stalks"] / g["reachable_visible_stalks"]
        assert {"stitch", "check", "total"} <= set(g["median_wall_s"])
    # The datasets were kept where asked (a variant's under its name) and are reused.
    assert (tmp_path / "data" / "s7-leaves-1000-f3-x0.3" / "manifest.json").is_file()
    assert (tmp_path / "data" / "s7-1000-f3-x0.3" / "manifest.json").is_file()
