"""``stalkbot bench control`` end to end with tiny counts (idle phase only: the loaded phase's
pipeline B cloud is a million-point twin scene): a real ``stalkbot serve`` is started, routines
run with heartbeats on the safety path, e-stops go through both paths, and every figure is
printed beside its target and written as JSON."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from server.cli.bench_control import report

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]

pytestmark = pytest.mark.slow


def test_bench_control_idle_with_tiny_counts(tmp_path: Path) -> None:
    out = tmp_path / "figures.json"
    proc = subprocess.run(
        [*STALKBOT, "bench", "control", "--routines", "2", "--estops", "4", "--no-load",
         "--json", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(out.read_text())
    idle = figures["idle"]
    assert "loaded" not in figures
    assert sum(idle["outcomes"].values()) == 2 and idle["faults"] == {}, idle
    # the e-stops take turns between the safety path and the API's route, each reset after
    assert idle["estop_ms"]["n"] == 2 and idle["estop_api_ms"]["n"] == 2
    assert 0 < idle["estop_ms"]["p50"] < 100 and 0 < idle["estop_api_ms"]["p50"] < 100
    loop = idle["loop"]
    assert loop["ticks"] > 2 * 250  # two routines of seconds each, at 250 Hz
    assert loop["period_p50_ms"] == pytest.approx(4.0, abs=0.5)
    if os.geteuid() == 0:
        assert figures["realtime_priority"] is True
    printed = proc.stdout.splitlines()
    assert printed == report(figures)
    assert any(line.startswith("idle: faults 0") and "(meets 0)" in line for line in printed)
    assert any("safety path: p50" in line for line in printed)


def test_the_report_says_which_target_a_phase_misses() -> None:
    phase = {
        "routines": 3,
        "seconds": 12.0,
        "outcomes": {"missed": 2, "fault": 1},
        "faults": {"heartbeat_timeout": 1},
        "loop": {"period_p50_ms": 4.0, "period_p99_ms": 6.2, "period_max_ms": 9.0, "ticks": 3000,
                 "missed": 12},
        "estop_ms": {"n": 2, "p50": 3.0, "p99": 12.5, "max": 12.5},
        "estop_api_ms": {"n": 0},
    }  # fmt: skip
    lines = report({"realtime_priority": False, "idle": phase, "loaded": copy.deepcopy(phase)})
    assert lines[0] == "control loop at real-time priority: False"
    faults = [line for line in lines if ": faults " in line]
    assert len(faults) == 2 and all("MISSES 0" in f and "heartbeat_timeout" in f for f in faults)
    assert sum("MISSES p99 <= 5 ms" in line for line in lines) == 2
    assert sum("MISSES p99 <= 10 ms" in line for line in lines) == 2
    assert not any("API route" in line for line in lines)  # no e-stop went that way
