"""``stalkbot arm simulate`` (one penetrometer routine on the simulated robot) and
``stalkbot bench arm`` (IK rate, real-time loop periods, time to target, e-stop stopping).

``simulate`` places one upright stalk at the target (22 mm, 76 N unless ``--stalk-diameter`` /
``--rind-strength`` say otherwise), or takes the stalks of a twin dataset (``--twin``) with the
robot at ``--robot-pose x,y,yaw`` in the twin's world frame. It writes the reading's JSON.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from hardware.config import RobotConfig
from hardware.faults import check_fault_name
from hardware.sim.run import simulate_reading
from hardware.sim.stalks import StalkGeometry, from_truth
from pipeline.cloud import atomic_write, parse_vector
from server.cli.app import arm_app, bench_app, fail


def _twin_stalks(twin: Path, robot_pose: str) -> list[StalkGeometry]:
    from pipeline.twin.dataset import load_dataset

    x, y, yaw = parse_vector(robot_pose, "--robot-pose")
    c, s = math.cos(yaw), math.sin(yaw)
    T_world_robot = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    stalks = from_truth(load_dataset(twin).truth.stalks, np.linalg.inv(T_world_robot))
    if not stalks:
        fail(f"{twin}: the twin's truth has no stalks")
    return stalks


@arm_app.command("simulate")
def simulate(
    target: Annotated[str, typer.Option(help="grasp point x,y,z in the robot frame, metres")],
    json_out: Annotated[Path, typer.Option("--json", help="write the reading JSON here")],
    stalk_diameter: Annotated[
        float | None, typer.Option(help="diameter of the stalk placed at the target, m")
    ] = None,
    rind_strength: Annotated[
        float | None, typer.Option(help="rind strength of the placed stalk, N")
    ] = None,
    twin: Annotated[
        Path | None, typer.Option(help="take the stalks from this twin dataset instead")
    ] = None,
    robot_pose: Annotated[
        str, typer.Option(help="with --twin: robot x,y (m) and yaw (rad) in the world")
    ] = "0,0,0",
    seed: Annotated[int, typer.Option(help="random seed of the simulation")] = 0,
    fault: Annotated[
        str | None,
        typer.Option(
            help="inject a fault: encoder_dropout, comm_timeout, "
            "motor_stall, loadcell_saturation or vblock_stuck"
        ),
    ] = None,
    realtime: Annotated[bool, typer.Option(help="run at wall-clock speed")] = False,
) -> None:
    """Run one full gripping and penetrometer routine on the simulated robot."""
    if fault is not None:
        check_fault_name(fault)
    t = parse_vector(target, "--target")
    stalks = _twin_stalks(twin, robot_pose) if twin is not None else None
    reading = simulate_reading(
        t, stalks=stalks, diameter_m=stalk_diameter, rind_strength_n=rind_strength,
        seed=seed, fault=fault, realtime=realtime,
    )  # fmt: skip
    with atomic_write(json_out, "w") as f:
        f.write(json.dumps(reading.summary(), indent=2))  # type: ignore[arg-type]
    d = "-" if reading.diameter_m is None else f"{reading.diameter_m * 1000:.1f} mm"
    f_n = "-" if reading.peak_force_n is None else f"{reading.peak_force_n:.1f} N"
    why = f" ({reading.reason})" if reading.reason else ""
    print(f"{reading.outcome}{why}: diameter {d}, peak force {f_n}, {reading.time_s:.2f} s")


@bench_app.command("arm")
def bench_arm(
    ik_batch: Annotated[int, typer.Option(help="targets per IK batch")] = 1_000_000,
    loop_s: Annotated[float, typer.Option(help="real-time control loop run, s")] = 3.0,
    targets: Annotated[int, typer.Option(help="random workspace targets timed")] = 30,
    estop_runs: Annotated[int, typer.Option(help="real-time e-stop trials (median)")] = 3,
    estop_sweep: Annotated[int, typer.Option(help="simulated e-stops per target")] = 12,
    estop_targets: Annotated[int, typer.Option(help="workspace targets of the sweep")] = 5,
    seed: Annotated[int, typer.Option(help="seed of the random targets")] = 0,
    rt_priority: Annotated[
        int | None, typer.Option(help="also run the loop under SCHED_FIFO at this priority")
    ] = None,
) -> None:
    """Print IK solves/s, real-time loop period error, time to target and e-stop stopping."""
    from hardware import bench

    cfg = RobotConfig()
    rate = bench.ik_rate(cfg, ik_batch)
    print(f"IK (batched, {ik_batch} targets, median of 5): {rate / 1e6:.2f} M solves/s")
    for prio in (None, rt_priority) if rt_priority is not None else (None,):
        lp = bench.loop_periods(cfg, loop_s, prio)
        how = (
            "normal priority"
            if prio is None
            else (
                f"SCHED_FIFO {prio}" if lp["realtime_priority"] else "SCHED_FIFO refused by the OS"
            )
        )
        print(
            f"control loop at {cfg.gains.rate_hz:.0f} Hz, real time, {how}, {int(lp['ticks'])} "
            f"periods: period error p50 {lp['error_p50_s'] * 1e3:.3f} ms, p99 "
            f"{lp['error_p99_s'] * 1e3:.3f} ms, max {lp['error_max_s'] * 1e3:.3f} ms; wake-up "
            f"lateness p50 {lp['late_p50_s'] * 1e3:.3f} ms, p99 {lp['late_p99_s'] * 1e3:.3f} ms, "
            f"max {lp['late_max_s'] * 1e3:.3f} ms; missed periods {int(lp['missed'])}"
            + ("; a stall faulted the supervisor" if lp["faulted"] else "")
        )
        gaps = bench.busy_loop_gaps(1.0, prio)
        print(
            f"  machine check ({how}): a busy loop lost the CPU for up to "
            f"{gaps['max_s'] * 1e3:.1f} ms, {int(gaps['over_2ms'])} times over 2 ms in 1 s"
        )
    times = bench.time_to_target(cfg)
    print(
        "time to target (after the imaging hold), thesis targets: "
        + ", ".join(f"{t:.2f} s" for t in times)
    )
    for stalks_only in (True, False) if targets > 0 else ():
        ws = bench.workspace_targets(cfg, targets, seed, stalks_only=stalks_only)
        t_ws = np.asarray(bench.time_to_target(cfg, ws))
        where = (
            f"where stalks stand (|y| > {cfg.trajectory.corridor_half_width_m:.2f} m, outside "
            "the robot's corridor)"
            if stalks_only
            else "anywhere in reach (also above the robot's own corridor)"
        )
        print(
            f"time to target over {targets} random targets {where}: median "
            f"{np.median(t_ws):.2f} s, p90 {np.percentile(t_ws, 90):.2f} s, worst "
            f"{t_ws.max():.2f} s at {_xyz(ws[np.argmax(t_ws)])}"
        )
    runs = [bench.estop_stop(cfg) for _ in range(max(1, estop_runs))]
    lat = statistics.median(r["zero_command_latency_s"] for r in runs)
    slow = statistics.median(r["time_to_1pct_s"] for r in runs)
    v0 = statistics.median(r["joint_speed_at_estop_rad_s"] for r in runs)
    print(
        f"e-stop, real time (median of {len(runs)}, at {v0:.2f} rad/s): zero velocity commanded "
        f"after {lat * 1e3:.3f} ms (period {cfg.period_s * 1e3:.1f} ms); joints below 1 % of "
        f"their limit after {slow * 1e3:.0f} ms"
    )
    sweep_targets = np.vstack(
        [bench.TARGETS_M, bench.workspace_targets(cfg, estop_targets, seed + 1)]
    )
    sweep = bench.estop_sweep(cfg, max(1, estop_sweep), sweep_targets)
    stops = np.array([tr.joints_stop_s for tr in sweep])
    worst = sweep[int(np.argmax(stops))]
    stage = np.array([tr.stage_stop_s for tr in sweep])
    zero = max(tr.zero_command_s for tr in sweep)
    print(
        f"e-stop sweep ({len(sweep)} e-stops over the approach to {len(sweep_targets)} targets, "
        f"simulated time): zero velocity commanded within {zero * 1e3:.1f} ms; arm joints below "
        f"1 % of their limit after median {np.median(stops) * 1e3:.0f} ms, worst "
        f"{worst.joints_stop_s * 1e3:.0f} ms (from {worst.joint_speed_rad_s:.2f} rad/s); stage "
        f"below 1 % after median {np.median(stage) * 1e3:.0f} ms, worst {stage.max() * 1e3:.0f} "
        "ms (8 m/s^2, Appendix D)"
    )


def _xyz(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ") m"
