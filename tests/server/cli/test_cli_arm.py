"""``stalkbot arm simulate`` and ``stalkbot bench arm`` end to end, through the console script."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

STALKBOT = Path(sys.executable).with_name("stalkbot")
KEYS = {"outcome", "time_s", "diameter_m", "peak_force_n", "phases", "events", "final_state"}


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(STALKBOT), *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def test_simulate_writes_the_reading(tmp_path: Path) -> None:
    out = tmp_path / "reading.json"
    p = run("arm", "simulate", "--target", "0.1,0.38,0.6", "--json", str(out), "--seed", "3")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("measured")
    r = json.loads(out.read_text())
    assert set(r) == KEYS
    assert r["outcome"] == "measured"
    assert abs(r["diameter_m"] - 0.022) <= 0.001  # the default 22 mm stalk
    assert r["peak_force_n"] == pytest.approx(76.3, rel=0.25)  # and 76 N rind
    assert [ph["name"] for ph in r["phases"]][:4] == ["hold", "stage", "align", "approach"]
    assert all(set(ph) == {"name", "t_start", "t_end"} for ph in r["phases"])
    assert [e["name"] for e in r["events"]] == ["activate", "deactivate"]
    assert set(r["events"][0]) == {"t_s", "name", "from_state", "to_state", "detail"}
    assert len(r["final_state"]["positions"]) == len(r["final_state"]["velocities"]) == 3


@pytest.mark.slow
def test_simulate_placed_stalk_and_fault(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    p = run("arm", "simulate", "--target", "0.2,-0.38,1.0", "--json", str(out),
            "--stalk-diameter", "0.030", "--rind-strength", "120")  # fmt: skip
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert abs(r["diameter_m"] - 0.030) <= 0.001 and r["peak_force_n"] > 80
    p = run("arm", "simulate", "--target", "0.1,0.38,0.6", "--json", str(out),
            "--fault", "encoder_dropout")  # fmt: skip
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["outcome"] == "fault"
    assert any(e["name"] == "encoder_dropout" and e["to_state"] == "fault" for e in r["events"])
    assert np.abs(r["final_state"]["velocities"]).max() < 0.05


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--target", "2,0,0.6"], "unreachable: beyond the arm's reach"),
        (["--target", "0.05,0.05,0.6"], "unreachable: closer to the stage"),
        (["--target", "0.1,0.38,3"], "unreachable: height outside"),
        (["--target", "nan,0.38,0.6"], "--target must be three finite numbers"),
        (["--target", "0.1,0.38"], "--target must be three"),
        (["--target", "0.1,0.38,0.6", "--fault", "gremlins"], "unknown fault 'gremlins'"),
        (["--target", "0.1,0.38,0.6", "--stalk-diameter", "0.2"], "below the gripper"),
        (["--target", "0.1,0.38,0.6", "--rind-strength", "-3"], "rind strength must be > 0"),
        (["--target", "0.1,0.38,0.6", "--twin", "/nonexistent/twin"], "no such dataset"),
    ],
)
def test_bad_input_is_one_line_and_no_motion(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "r.json"
    p = run("arm", "simulate", "--json", str(out), *args)
    assert p.returncode == 1
    assert p.stderr.startswith("error: ") and p.stderr.count("\n") == 1, p.stderr
    assert message in p.stderr
    assert "Traceback" not in p.stderr
    assert not out.exists()


@pytest.mark.slow
def test_simulate_on_a_twin_field(tmp_path: Path) -> None:
    twin = tmp_path / "twin"
    # Today's field without clumps: the test needs a stalk with no neighbour within the
    # gripper's reach, which a field where a third of the plants are clumps may not have.
    p = run("twin", "generate", str(twin), "--frames", "1", "--scale", "0.2", "--no-stereo",
            "--variant", "baseline", timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    from pipeline.twin.dataset import load_dataset

    stalks = load_dataset(twin).truth.stalks
    xy = np.array([s.base[:2] for s in stalks])
    reach = np.hypot(xy[:, 0], xy[:, 1])
    gaps = np.array([np.sort(np.hypot(*(xy - c).T))[1] for c in xy])
    # The reachable stalk standing most apart, so the fingers can only close on it.
    candidates = np.flatnonzero((reach > 0.25) & (reach < 0.55))
    assert candidates.size
    ok = candidates[np.argsort(-gaps[candidates])]
    assert gaps[ok[0]] > 0.04
    s = stalks[int(ok[0])]
    target = ",".join(f"{v:.4f}" for v in (*s.base[:2], 0.6))
    out = tmp_path / "r.json"
    p = run("arm", "simulate", "--target", target, "--json", str(out), "--twin", str(twin))
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["outcome"] == "measured"
    assert abs(r["diameter_m"] - 2 * s.radius) <= 0.001
    assert r["peak_force_n"] == pytest.approx(s.rind_strength_n, rel=0.25)
    # a grasp point between the stalks misses
    miss = ",".join(f"{v:.4f}" for v in (*(xy[ok[0]] + [0.0, -0.2]), 0.6))
    p = run("arm", "simulate", "--target", miss, "--json", str(out), "--twin", str(twin))
    assert p.returncode == 0 and json.loads(out.read_text())["outcome"] == "missed"


@pytest.mark.slow
def test_bench_arm_prints_the_figures() -> None:
    p = run("bench", "arm", "--ik-batch", "20000", "--loop-s", "0.5", "--estop-runs", "1",
            "--estop-sweep", "2", "--targets", "3", "--estop-targets", "1")  # fmt: skip
    assert p.returncode == 0, p.stderr
    for words in ("M solves/s", "period error p50", "time to target", "e-stop", "sweep"):
        assert words in p.stdout
