"""``stalkbot detect cylinder`` and ``stalkbot bench cylinder`` end to end (subprocess)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cloud import PointCloud, write_cloud
from pipeline.results import DetectionResult
from server.cli import app

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
RUNNER = CliRunner()


def run(*args: str) -> subprocess.CompletedProcess[str]:
    """The real command in a subprocess: exit codes and the one-line error messages."""
    return subprocess.run([*STALKBOT, *args], capture_output=True, text=True, timeout=300)


def run_ok(*args: str) -> str:
    """A command that must succeed, in-process (no interpreter start-up per call)."""
    result = RUNNER.invoke(app, list(args))
    assert result.exit_code == 0, (result.output, result.exception)
    return result.output


@pytest.fixture(scope="module")
def stalk_ply(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A camera-frame cloud: the near side of a 12 mm stalk (axis -y) at 0.4 m, plus clutter."""
    rng = np.random.default_rng(0)
    t = rng.uniform(-0.15, 0.15, 12_000)
    phi = rng.uniform(math.pi * 1.15, math.pi * 1.85, 12_000)  # the arc facing the camera
    xyz = np.column_stack([0.012 * np.cos(phi), t, 0.4 + 0.012 * np.sin(phi)]) + rng.normal(
        0, 0.0008, (12_000, 3)
    )
    xyz = np.vstack([xyz, rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (3000, 3))])
    path = tmp_path_factory.mktemp("cyl") / "stalk.ply"
    write_cloud(PointCloud(xyz, np.full(xyz.shape, 100, np.uint8)), path)
    return path


def test_detect_writes_the_result_json(stalk_ply: Path, tmp_path: Path) -> None:
    out = tmp_path / "res.json"
    cam = ("--up", "0,-1,0", "--seed", "1")
    printed = run_ok("detect", "cylinder", str(stalk_ply), "--json", str(out), *cam)
    assert "target 0" in printed
    res = DetectionResult.read(out)
    assert res.pipeline == "cylinder" and res.target == 0
    s = res.stalks[0]
    assert abs(s.radius - 0.012) < 0.001
    assert s.score >= 20
    assert {"load", "filter", "normals", "ransac", "refine", "vote"} <= set(res.timings_s)
    assert res.params["max_iterations"] == 10_000 and res.params["repeats"] == 30
    # --plane-height moves the crossing along the axis: here 0.05 m above the camera.
    out2 = tmp_path / "res2.json"
    run_ok(
        "detect", "cylinder", str(stalk_ply), "--json", str(out2), *cam, "--plane-height", "0.05"
    )
    crossing = json.loads(out2.read_text())["stalks"][0]["crossing"]
    assert abs(crossing[1] - (-0.05)) < 1e-6


def test_params_file_and_thesis_set(stalk_ply: Path, tmp_path: Path) -> None:
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"repeats": 5, "radius_min_m": 0.008}))
    out = tmp_path / "res.json"
    cam = ("--up", "0,-1,0", "--seed", "2")
    run_ok("detect", "cylinder", str(stalk_ply), "--json", str(out), *cam, "--params", str(params))
    res = json.loads(out.read_text())
    assert res["params"]["repeats"] == 5 and res["params"]["radius_min_m"] == 0.008
    run_ok("detect", "cylinder", str(stalk_ply), "--json", str(out), *cam, "--params", "thesis")
    res = json.loads(out.read_text())
    assert res["params"]["radius_max_m"] == 0.015 and res["params"]["probability"] is None
    assert res["target"] == 0


def test_no_cylinder_is_an_empty_result_not_an_error(tmp_path: Path) -> None:
    cloud = tmp_path / "two.ply"
    write_cloud(PointCloud(np.array([[0.0, 0.0, 0.5], [0.01, 0.0, 0.5]])), cloud)
    out = tmp_path / "res.json"
    r = run("detect", "cylinder", str(cloud), "--json", str(out))
    assert r.returncode == 0, r.stderr
    res = DetectionResult.read(out)
    assert res.stalks == [] and res.target is None and "no cylinder found" in (res.reason or "")
    assert "no cylinder found" in r.stdout


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--up", "0,0"], "--up must be three"),
        (["--up", "0,0,0"], "up must be a non-zero"),
        (["--params", "missing.json"], "missing.json: no such file"),
    ],
)
def test_user_mistakes_are_one_line_errors(
    stalk_ply: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    out = tmp_path / "res.json"
    r = run("detect", "cylinder", str(stalk_ply), "--json", str(out), *extra)
    assert r.returncode == 1
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr and not out.exists()


def test_bad_params_and_missing_cloud(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"radius_min_m": 0.02, "radius_max_m": 0.01}))
    r = run(
        "detect",
        "cylinder",
        str(tmp_path / "nope.ply"),
        "--json",
        str(tmp_path / "o.json"),
        "--params",
        str(bad),
    )
    assert r.returncode == 1 and "not valid cylinder parameters" in r.stderr
    r = run("detect", "cylinder", str(tmp_path / "nope.ply"), "--json", str(tmp_path / "o.json"))
    assert r.returncode == 1 and "nope.ply: no such file" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_bench_rejects_a_missing_peer() -> None:
    r = run("bench", "cylinder", "--scenes", "1", "--peer", "pcl", "/nonexistent/pcl_cylinder")
    assert r.returncode == 1 and "no such program" in r.stderr


@pytest.mark.slow
def test_bench_on_one_twin_scene(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    r = run("bench", "cylinder", "--scenes", "1", "--seed", "3", "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "hit rate" in r.stdout and "median times" in r.stdout
    summary = json.loads(out.read_text())["summary"]["stalkbot"]
    assert summary["scenes"] == 1 and summary["hit_rate"] == 1.0
