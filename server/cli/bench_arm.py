"""``stalkbot bench arm``: the arm's IK rate, real-time loop, time to target and e-stop stopping
(the benchmark's parts are :mod:`hardware.bench`; every option's default comes from
:class:`hardware.bench.ArmBenchParams`)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from hardware.bench import ArmBenchParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default


def bench_arm(
    ik_batch: Annotated[int, typer.Option(help="targets per IK batch")] = default(
        ArmBenchParams, "ik_batch"
    ),
    loop_s: Annotated[float, typer.Option(help="real-time control loop run, s")] = default(
        ArmBenchParams, "loop_s"
    ),
    targets: Annotated[int, typer.Option(help="random workspace targets timed")] = default(
        ArmBenchParams, "targets"
    ),
    estop_runs: Annotated[int, typer.Option(help="real-time e-stop trials (median)")] = default(
        ArmBenchParams, "estop_runs"
    ),
    estop_sweep: Annotated[int, typer.Option(help="simulated e-stops per target")] = default(
        ArmBenchParams, "estop_sweep"
    ),
    estop_targets: Annotated[int, typer.Option(help="workspace targets of the sweep")] = default(
        ArmBenchParams, "estop_targets"
    ),
    seed: Annotated[int, typer.Option(help="seed of the random targets")] = default(
        ArmBenchParams, "seed"
    ),
    rt_priority: Annotated[
        int | None, typer.Option(help="also run the loop under SCHED_FIFO at this priority")
    ] = default(ArmBenchParams, "rt_priority"),
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Print IK solves/s, real-time loop period error, time to target and e-stop stopping."""
    import statistics

    import numpy as np

    from hardware import bench
    from hardware.config import RobotConfig

    p = build_model(ArmBenchParams, "benchmark settings", ik_batch=ik_batch, loop_s=loop_s,
                    targets=targets, estop_runs=estop_runs, estop_sweep=estop_sweep,
                    estop_targets=estop_targets, seed=seed, rt_priority=rt_priority)  # fmt: skip
    cfg = RobotConfig()
    figures: dict[str, Any] = {}
    rate = bench.ik_rate(cfg, p.ik_batch)
    figures["ik_solves_per_s"] = rate
    print(f"IK (batched, {p.ik_batch} targets, median of 5): {rate / 1e6:.2f} M solves/s")
    figures["loop"] = {}
    for prio in (None, p.rt_priority) if p.rt_priority is not None else (None,):
        lp = bench.loop_periods(cfg, p.loop_s, prio)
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
        key = "normal" if prio is None else f"fifo_{prio}"
        figures["loop"][key] = {**lp, "busy_loop_gap_max_s": gaps["max_s"],
                                "busy_loop_gaps_over_2ms": gaps["over_2ms"]}  # fmt: skip
    times = bench.time_to_target(cfg)
    figures["time_to_target_s"] = {"thesis_targets": times}
    print(
        "time to target (after the imaging hold), thesis targets: "
        + ", ".join(f"{t:.2f} s" for t in times)
    )
    for stalks_only in (True, False) if p.targets > 0 else ():
        ws = bench.workspace_targets(cfg, p.targets, p.seed, stalks_only=stalks_only)
        t_ws = np.asarray(bench.time_to_target(cfg, ws))
        where = (
            f"where stalks stand (|y| > {cfg.trajectory.corridor_half_width_m:.2f} m, outside "
            "the robot's corridor)"
            if stalks_only
            else "anywhere in reach (also above the robot's own corridor)"
        )
        print(
            f"time to target over {p.targets} random targets {where}: median "
            f"{np.median(t_ws):.2f} s, p90 {np.percentile(t_ws, 90):.2f} s, worst "
            f"{t_ws.max():.2f} s at {_xyz(ws[np.argmax(t_ws)])}"
        )
        figures["time_to_target_s"]["stalks" if stalks_only else "anywhere"] = {
            "median": float(np.median(t_ws)),
            "p90": float(np.percentile(t_ws, 90)),
            "worst": float(t_ws.max()),
        }
    runs = [bench.estop_stop(cfg) for _ in range(p.estop_runs)]
    lat = statistics.median(r["zero_command_latency_s"] for r in runs)
    slow = statistics.median(r["time_to_1pct_s"] for r in runs)
    v0 = statistics.median(r["joint_speed_at_estop_rad_s"] for r in runs)
    print(
        f"e-stop, real time (median of {len(runs)}, at {v0:.2f} rad/s): zero velocity commanded "
        f"after {lat * 1e3:.3f} ms (period {cfg.period_s * 1e3:.1f} ms); joints below 1 % of "
        f"their limit after {slow * 1e3:.0f} ms"
    )
    figures["estop_real_time"] = {"zero_command_latency_s": lat, "time_to_1pct_s": slow,
                                  "joint_speed_at_estop_rad_s": v0}  # fmt: skip
    sweep_targets = np.vstack(
        [bench.TARGETS_M, bench.workspace_targets(cfg, p.estop_targets, p.seed + 1)]
    )
    sweep = bench.estop_sweep(cfg, p.estop_sweep, sweep_targets)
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
    figures["estop_sweep_simulated"] = {
        "estops": len(sweep),
        "zero_command_max_s": zero,
        "joints_stop_median_s": float(np.median(stops)),
        "joints_stop_worst_s": worst.joints_stop_s,
        "stage_stop_median_s": float(np.median(stage)),
        "stage_stop_worst_s": float(stage.max()),
    }
    record_run("arm", p.model_dump(mode="json"), figures,
               ["ik_solves_per_s", "loop.normal.error_p99_s", "time_to_target_s.stalks.median",
                "estop_sweep_simulated.joints_stop_worst_s"],
               record=record, records_dir=records_dir)  # fmt: skip


def _xyz(p: Any) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ") m"
