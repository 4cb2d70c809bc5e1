"""One full penetrometer routine on the simulated robot: what ``stalkbot arm simulate`` and
the benchmarks run."""

from __future__ import annotations

import numpy as np

from hardware.clock import RealClock, SimClock
from hardware.config import RobotConfig
from hardware.faults import check_fault_name
from hardware.penetrometer import Reading, run_routine
from hardware.robot import Robot
from hardware.sim.backend import SimParams, SimRobot
from hardware.sim.stalks import LeafGeometry, StalkGeometry, upright_stalk
from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken, ProgressCallback


def make_sim_robot(
    config: RobotConfig | None = None,
    stalks: list[StalkGeometry] | None = None,
    *,
    leaves: list[LeafGeometry] | None = None,
    seed: int | np.random.Generator | None = 0,
    fault: str | None = None,
    realtime: bool = False,
    params: SimParams | None = None,
    log: bool = False,
) -> tuple[Robot, SimRobot]:
    """A :class:`Robot` driving a fresh simulation (at home), on a simulated or real clock."""
    cfg = config or RobotConfig()
    if fault is not None:
        check_fault_name(fault)
    clock = RealClock() if realtime else SimClock()
    sim = SimRobot(cfg, clock, stalks, leaves=leaves, seed=seed, fault=fault, params=params)
    return Robot(sim, cfg, clock, log=log), sim


def simulate_reading(
    target: np.ndarray,
    *,
    stalks: list[StalkGeometry] | None = None,
    leaves: list[LeafGeometry] | None = None,
    diameter_m: float | None = None,
    rind_strength_n: float | None = None,
    config: RobotConfig | None = None,
    seed: int = 0,
    fault: str | None = None,
    realtime: bool = False,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> Reading:
    """Run the routine on ``target`` (robot frame). Without ``stalks``, one upright stalk
    (22 mm, 76 N unless given) stands at the target; ``diameter_m`` / ``rind_strength_n``
    only apply to that stalk."""
    t = np.asarray(target, dtype=np.float64).reshape(3)
    if stalks is None:
        d = 0.022 if diameter_m is None else diameter_m
        g = (config or RobotConfig()).gripper
        if not 0.0 < d < g.open_gap_m:
            raise StalkbotError(
                f"stalk diameter {d} m must be > 0 and below the gripper's opening {g.open_gap_m} m"
            )
        if rind_strength_n is not None and rind_strength_n <= 0:
            raise StalkbotError(f"rind strength must be > 0 N, got {rind_strength_n}")
        stalks = [upright_stalk(t, d, *(() if rind_strength_n is None else (rind_strength_n,)))]
    elif diameter_m is not None or rind_strength_n is not None:
        raise StalkbotError(
            "--stalk-diameter/--rind-strength describe a placed stalk; "
            "they cannot be combined with stalks from a twin field"
        )
    robot, sim = make_sim_robot(
        config, stalks, leaves=leaves, seed=seed, fault=fault, realtime=realtime
    )
    reading = run_routine(robot, t, progress=progress, cancel=cancel)
    return reading.model_copy(update={"stalk": sim.last_gripped})
