"""``stalkbot detect stalks`` and ``stalkbot bench stalks`` end to end (subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cloud import PointCloud, write_cloud
from pipeline.evaluate import match_stalks
from pipeline.results import DetectionResult
from pipeline.stalks.bench import evaluate_row, run_cloud, scene_dataset, scored_truth
from pipeline.stalks.params import StalkParams

VERTICAL = [(0.0, 0.0), (0.15, 0.02), (0.4, -0.03)]


def scene(rng: np.random.Generator) -> PointCloud:
    """Brown ground at z = 0 and the camera-facing halves of three 1 cm stalks, 0.9 m tall."""
    parts = []
    for x, y in VERTICAL:
        t, z = rng.uniform(-np.pi, 0.0, 12000), rng.uniform(0.0, 0.9, 12000)
        parts.append(np.column_stack([x + 0.01 * np.cos(t), y + 0.01 * np.sin(t), z]))
    g = rng.uniform((-0.3, -0.3, -0.002), (1.0, 0.3, 0.002), (120000, 3))
    rgb = np.concatenate([np.tile((60, 160, 60), (36000, 1)), np.tile((120, 90, 50), (len(g), 1))])
    return PointCloud(np.concatenate([*parts, g]), rgb.astype(np.uint8))


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A camera-like rigid transform: tilted, turned and shifted."""
    a, b = rng.uniform(0.1, 0.3, 2)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3] = rz @ rx
    t[:3, 3] = rng.uniform(-1, 1, 3)
    return t


STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*STALKBOT, *args], capture_output=True, text=True, timeout=300, check=False
    )


@pytest.fixture(scope="module")
def tilted_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    path = tmp_path_factory.mktemp("stalks") / "scene.ply"
    write_cloud(scene(rng).transformed(pose), path)
    return path, pose


@pytest.mark.slow
def test_detect_stalks_writes_result_in_input_frame(tilted_scene, tmp_path: Path) -> None:
    path, pose = tilted_scene
    out = tmp_path / "r.json"
    up = ",".join(str(v) for v in pose[:3, 2])
    proc = run("detect", "stalks", str(path), "--json", str(out), "--up", up)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["stalks"] == 3
    res = DetectionResult.read(out)
    assert res.pipeline == "stalks" and "load" in res.timings_s
    # Bases back in the input frame: the true bases mapped by the pose.
    bases = np.array([s.base for s in res.stalks])
    true = np.array([pose[:3, :3] @ (x, y, 0.0) + pose[:3, 3] for x, y in VERTICAL])
    d = np.linalg.norm(bases[:, None] - true[None], axis=2).min(axis=0)
    assert (d < 0.02).all()


@pytest.mark.slow
def test_detect_stalks_published_set_and_params_file(tilted_scene, tmp_path: Path) -> None:
    path, pose = tilted_scene
    up = ",".join(str(v) for v in pose[:3, 2])
    proc = run("detect", "stalks", str(path), "--json", str(tmp_path / "a.json"), "--up", up,
               "--set", "published")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert DetectionResult.read(tmp_path / "a.json").params["slices"]["alpha"] == 40.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"cone_angle_rad": -1}))
    proc = run("detect", "stalks", str(path), "--json", str(tmp_path / "b.json"),
               "--params", str(bad))  # fmt: skip
    assert proc.returncode == 1
    assert proc.stderr.startswith("error:") and "cone_angle_rad" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b.json").exists()


@pytest.mark.slow
def test_detect_stalks_user_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    blob = tmp_path / "blob.ply"
    write_cloud(PointCloud(rng.normal(0, 0.3, (3000, 3))), blob)
    cases = [
        (["detect", "stalks", str(blob), "--json", str(tmp_path / "o.json")], "--up"),
        (["detect", "stalks", str(tmp_path / "none.ply"), "--json", "o.json"], "no such file"),
        (["detect", "stalks", str(blob), "--json", "o.json", "--up", "0,1"], "three"),
        (["detect", "stalks", str(blob), "--json", "o.json", "--set", "best"], "published"),
    ]
    for args, needle in cases:
        proc = run(*args)
        assert proc.returncode == 1, (args, proc.stderr)
        assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_bench_stalks_on_a_twin_scene(tmp_path: Path) -> None:
    """One small twin flash scene (generated, 5 frames stitched by ICP) through both sets (the
    clumps variant's own scenes are test_clumps's)."""
    out = tmp_path / "bench.json"
    cache = str(tmp_path / "twin")
    proc = run("bench", "stalks", "--scenes", "1", "--first-seed", "7", "--train-scenes", "1",
               "--train-seed", "3", "--variant", "baseline", "--scale",
               "0.25", "--row-length", "0", "--thin-points", "300000", "--cache", cache,
               "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "published discrete baseline/held_out" in proc.stdout
    assert "default   discrete baseline/train" in proc.stdout
    assert "default   thin 300k" in proc.stdout
    figures = json.loads(out.read_text())
    assert {k for k in figures["default"] if k.startswith("discrete ")} == {
        f"discrete baseline/{s}" for s in ("train", "held_out")
    }
    assert (tmp_path / "twin" / "flash_seed3_frames5_scale0.25" / "manifest.json").exists()
    pub = figures["published"]["discrete baseline/held_out"]
    dflt = figures["default"]["discrete baseline/held_out"]
    thin = figures["default"]["discrete_thinned"]
    assert thin["median_points"] == 300000 < dflt["median_points"]
    assert thin["precision"] >= 0.85 and thin["tp"] >= 5
    assert {"detect", "detect_cpu", "normals"} <= set(thin["median_times_s"])
    # The thesis's behaviour: precision well above recall (0.95 / 0.51 there).
    assert pub["precision"] >= 0.65 and pub["precision"] > pub["recall"]
    assert dflt["precision"] >= 0.85 and dflt["tp"] >= 8
    assert {"stitch", "level", "normals", "slices", "lines"} <= set(dflt["median_times_s"])
    # The cached scene is reused, and continuous scoring runs on a short stretch of it.
    ds = scene_dataset(tmp_path / "twin", 7, scale=0.25)
    c = evaluate_row(ds, StalkParams.improved(), window=3, stride=1, stitching="poses")
    assert c.clouds == 3 and c.detections >= c.stalk_map.count > 0
    # Each stalk gets several chances: tracking finds more than one cloud does (6.2.2).
    truth = scored_truth(ds.truth)
    single = [
        match_stalks(run_cloud(ds.frames[s : s + 3], StalkParams.improved(), "poses").stalks,
                     truth).scores.recall
        for s in range(3)
    ]  # fmt: skip
    assert c.scores.precision >= 0.8 and c.scores.recall > max(single)
    assert c.stalk_map.mean_diameter_m is not None and 0.01 < c.stalk_map.mean_diameter_m < 0.05


@pytest.mark.slow
def test_bench_stalks_user_errors() -> None:
    for args, needle in [
        (["--sets", "nope"], "unknown parameter set"),
        (["--stitch", "glue"], "--stitch"),
        (["--rows", "some"], "--rows"),
        (["--window", "0"], "--window"),
    ]:
        proc = run("bench", "stalks", "--scenes", "0", "--row-length", "0", *args)
        assert proc.returncode == 1 and needle in proc.stderr, (args, proc.stderr)
