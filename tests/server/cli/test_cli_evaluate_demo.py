"""``stalkbot evaluate`` and ``stalkbot demo`` end to end, through the installed command."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.evaluate import Truth, TruthStalk
from pipeline.results import DetectionResult, GraspPoint, Stalk

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*STALKBOT, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def write_case(tmp_path: Path) -> tuple[Path, Path]:
    truth = Truth(
        window_m=(0.0, 1.0),
        stalks=[
            TruthStalk(id=10, base=(0.0, 0.5, 0.0), top=(0.0, 0.5, 1.0), radius=0.01,
                       visible_points=900),
            TruthStalk(id=11, base=(0.2, 0.5, 0.0), top=(0.2, 0.5, 1.0), radius=0.01,
                       visible_points=900),
        ],
    )  # fmt: skip
    result = DetectionResult(
        pipeline="grasp",
        stalks=[Stalk(base=(0.005, 0.5, 0.1), top=(0.005, 0.5, 0.9)),
                Stalk(base=(0.6, 0.5, 0.1), top=(0.6, 0.5, 0.9))],
        grasp_points=[GraspPoint(position=(0.0, 0.49, 0.5)), GraspPoint(position=(0.4, 0.5, 0.5))],
    )  # fmt: skip
    return result.write(tmp_path / "result.json"), truth.write(tmp_path / "truth.json")


def test_evaluate_prints_scores(tmp_path: Path) -> None:
    result, truth = write_case(tmp_path)
    p = run("evaluate", str(result), str(truth))
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    s = out["stalks"]["scores"]
    assert (s["tp"], s["fp"], s["fn"]) == (1, 1, 1)
    assert s["precision"] == pytest.approx(0.5) and s["recall"] == pytest.approx(0.5)
    assert out["stalks"]["missed_truth_ids"] == [11]
    g = out["grasp_points"]
    assert (g["correct"], g["wrong"]) == (1, 1) and g["covered_truth_ids"] == [10]


def _apply(t: np.ndarray, p: tuple[float, float, float]) -> tuple[float, float, float]:
    q = t[:3, :3] @ np.asarray(p) + t[:3, 3]
    return (float(q[0]), float(q[1]), float(q[2]))


def test_evaluate_with_a_pose(tmp_path: Path) -> None:
    """The result in a camera frame, the truth in the world: --pose maps one onto the other."""
    result, truth = write_case(tmp_path)
    t = np.eye(4)
    t[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera y down, z forward (world +y)
    t[:3, 3] = [0.3, 0.0, 0.4]
    det = DetectionResult.read(result)
    inv = np.linalg.inv(t)
    cam = det.model_copy(
        update={
            "stalks": [Stalk(base=_apply(inv, s.base), top=_apply(inv, s.top)) for s in det.stalks],
            "grasp_points": [
                GraspPoint(position=_apply(inv, g.position)) for g in det.grasp_points
            ],
        }
    )
    cam.write(tmp_path / "cam.json")
    (tmp_path / "pose.json").write_text(json.dumps(t.tolist()))
    p = run(
        "evaluate", str(tmp_path / "cam.json"), str(truth), "--pose", str(tmp_path / "pose.json")
    )
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["stalks"]["scores"]["tp"] == 1
    assert json.loads(p.stdout)["grasp_points"]["correct"] == 1


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: [str(d / "missing.json"), str(d / "truth.json")], "missing.json: no such file"),
        (lambda d: [str(d / "truth.json"), str(d / "truth.json")], "not a detection result"),
        (lambda d: [str(d / "result.json"), str(d / "result.json")], "not a truth file"),
        (
            lambda d: [
                str(d / "result.json"),
                str(d / "truth.json"),
                "--pose",
                str(d / "truth.json"),
            ],
            "expected a 4x4 matrix",
        ),
    ],
)
def test_evaluate_bad_input_is_one_line(tmp_path: Path, make, message: str) -> None:  # type: ignore[no-untyped-def]
    write_case(tmp_path)
    p = run("evaluate", *make(tmp_path))
    assert p.returncode == 1
    assert p.stderr.startswith("error: ") and p.stderr.count("\n") == 1, p.stderr
    assert message in p.stderr


@pytest.mark.slow
def test_demo_runs_every_pipeline(tmp_path: Path) -> None:
    p = run("demo", "--scale", "0.25", "--seed", "3", "--out", str(tmp_path / "demo"), timeout=900)
    assert p.returncode == 0, p.stderr
    for row in ("B: stalks", "C: grasp points", "arm: penetrometer", "A: cylinder target"):
        assert row in p.stdout, p.stdout
    for profile in ("flash", "s7", "duo3d"):
        assert (tmp_path / "demo" / profile / "manifest.json").is_file()
