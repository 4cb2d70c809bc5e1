"""Measurements behind ``stalkbot bench arm``: batched IK rate, real-time loop period error,
time to target and e-stop stopping time. Each returns plain numbers; the CLI prints them."""

from __future__ import annotations

import statistics
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware import kinematics as kin
from hardware.clock import realtime_priority
from hardware.config import RobotConfig
from hardware.penetrometer import run_routine
from hardware.sim.run import make_sim_robot
from hardware.sim.stalks import upright_stalk
from hardware.trajectory import plan_approach
from pipeline.errors import StalkbotError


class ArmBenchParams(BaseModel):
    """What ``bench arm`` runs: ``ik_batch`` targets per IK batch, ``loop_s`` seconds of the
    real-time loop (also under SCHED_FIFO at ``rt_priority`` when given), ``targets`` random
    workspace targets timed, ``estop_runs`` real-time e-stop trials, and a simulated sweep of
    ``estop_sweep`` e-stops per target over ``estop_targets`` random targets."""

    model_config = ConfigDict(extra="forbid")

    ik_batch: int = Field(1_000_000, ge=1)
    loop_s: float = Field(3.0, gt=0.0)
    targets: int = Field(30, ge=0)
    estop_runs: int = Field(3, ge=1)
    estop_sweep: int = Field(12, ge=1)
    estop_targets: int = Field(5, ge=0)
    seed: int = Field(0, ge=0)
    rt_priority: int | None = Field(None, ge=1, le=99)


TARGETS_M = np.array([[0.10, 0.38, 0.60], [-0.15, 0.40, 1.10], [0.20, -0.38, 0.35]])
"""Stalks in the next row on either side (rows 0.76 m apart, robot centred)."""


def ik_rate(config: RobotConfig, n: int = 1_000_000, runs: int = 5, seed: int = 0) -> float:
    """Median batched IK solves per second over ``runs`` batches of ``n`` random targets."""
    rng = np.random.default_rng(seed)
    targets = rng.uniform([-0.7, -0.7, 0.0], [0.7, 0.7, 1.6], (n, 3))
    rates = []
    for _ in range(runs):
        t0 = time.perf_counter()
        kin.inverse(config.arm, config.stage, targets)
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def loop_periods(
    config: RobotConfig, duration_s: float = 3.0, rt_priority: int | None = None
) -> dict[str, float]:
    """Run the routine's approach in real time on the simulation. Period error: |actual period
    - nominal|; lateness: wake-up time - scheduled time (a late period is followed by a short
    one, as the loop keeps its deadline grid). ``faulted``: whether a stall longer than the
    feedback timeout made the supervisor stop the robot meanwhile (as it should)."""
    robot, _ = make_sim_robot(config, [upright_stalk(TARGETS_M[0])], realtime=True, log=True)
    segs = plan_approach(config, robot.read_state(), TARGETS_M[0])
    with realtime_priority(rt_priority) if rt_priority is not None else nullcontext(False) as rt:
        robot.activate()
        t_end = robot.clock.now() + duration_s
        for seg in segs:
            if robot.clock.now() >= t_end or not robot.follow(seg):
                break
        while robot.clock.now() < t_end:  # keeps its periods even if a stall faulted it
            robot.tick()
        robot.stop()
    periods = np.diff(np.asarray(robot.log.t_s))
    err = np.abs(periods - robot.period_s)
    late = np.asarray(robot.log.late_s)
    return {
        "realtime_priority": float(rt),
        "late_p50_s": float(np.percentile(late, 50)),
        "late_p99_s": float(np.percentile(late, 99)),
        "late_max_s": float(late.max()),
        "missed": float(robot.loop.skipped),
        "ticks": float(periods.size + 1),
        "period_mean_s": float(periods.mean()),
        "error_p50_s": float(np.percentile(err, 50)),
        "error_p99_s": float(np.percentile(err, 99)),
        "error_max_s": float(err.max()),
        "faulted": float(any(e.to_state == "fault" for e in robot.supervisor.events)),
    }


def busy_loop_gaps(duration_s: float = 1.0, rt_priority: int | None = None) -> dict[str, float]:
    """How long this machine takes the CPU away from a thread that never sleeps: the gaps
    between consecutive clock reads of a busy loop (s). Gaps of many milliseconds mean no
    user-space loop can hold its periods here, whatever it does."""
    gaps = []
    with realtime_priority(rt_priority) if rt_priority is not None else nullcontext(False):
        prev = time.perf_counter()
        t_end = prev + duration_s
        while prev < t_end:
            now = time.perf_counter()
            if now - prev > 2e-4:
                gaps.append(now - prev)
            prev = now
    g = np.asarray(gaps) if gaps else np.zeros(1)
    return {"max_s": float(g.max()), "over_2ms": float(np.sum(g > 0.002))}


def workspace_targets(
    config: RobotConfig, n: int, seed: int = 0, *, stalks_only: bool = True
) -> np.ndarray:
    """``n`` random targets (n, 3) spread uniformly over the reachable workspace (area of the
    annulus the arm reaches, the stage's stroke), each with a plannable approach. With
    ``stalks_only`` they lie outside the robot's own corridor (|y| above
    ``corridor_half_width_m``), where stalks can stand; else anywhere, above the robot too."""
    rng = np.random.default_rng(seed)
    arm, st = config.arm, config.stage
    r_lo = arm.min_reach_m + config.trajectory.approach_distance_m
    out: list[np.ndarray] = []
    home = np.array([st.home_z_m, *arm.home_rad])
    while len(out) < n:
        r = np.sqrt(rng.uniform(r_lo**2, arm.max_reach_m**2))
        phi = rng.uniform(-np.pi, np.pi)
        t = np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(st.min_z_m, st.max_z_m)])
        if stalks_only and abs(t[1]) <= config.trajectory.corridor_half_width_m:
            continue
        try:
            plan_approach(config, home, t)
        except StalkbotError:
            continue
        out.append(t)
    return np.array(out)


def time_to_target(config: RobotConfig, targets: np.ndarray = TARGETS_M) -> list[float]:
    """Simulated time from the end of the imaging hold to arrival at each target (a stalk
    standing there, the full routine run)."""
    out = []
    for target in targets:
        robot, _ = make_sim_robot(config, [upright_stalk(target)])
        reading = run_routine(robot, target)
        out.append(float(reading.time_to_target_s or np.nan))
    return out


def estop_stop(config: RobotConfig, at_s: float = 0.9) -> dict[str, float]:
    """E-stop during the align move (fast joints), real time: the control loop runs in a
    thread, the e-stop comes from this one. Returns the zero-command latency and the time
    until every joint is below 1 % of its velocity limit (both s), and the speed at e-stop."""
    robot, sim = make_sim_robot(config, [upright_stalk(TARGETS_M[0])], realtime=True)
    segs = plan_approach(config, robot.read_state(), TARGETS_M[0])
    robot.activate()

    def loop() -> None:
        for seg in segs:
            if not robot.follow(seg):
                return

    worker = threading.Thread(target=loop, daemon=True)
    worker.start()
    robot.clock.sleep_until(at_s)
    speed0 = np.abs(sim.qd[1:]).copy()
    t_call = robot.clock.now()
    robot.estop("benchmark")
    # The control thread is still running: read a snapshot, not the live deque.
    zero = [t for t, v in sim.command_log() if t >= t_call and not np.any(v)]
    latency = zero[0] - t_call if zero else np.inf
    limit = 0.01 * np.asarray(config.arm.velocity_limit_rad_s)
    t_slow = np.inf
    while robot.clock.now() - t_call < 1.0:
        fb = sim.joints.feedback(0.01)
        if fb is not None and (np.abs(fb.velocity_rad_s) < limit).all():
            t_slow = fb.t_s - t_call
            break
        time.sleep(0.0005)
    worker.join(timeout=2.0)
    return {
        "zero_command_latency_s": float(latency),
        "time_to_1pct_s": float(t_slow),
        "joint_speed_at_estop_rad_s": float(speed0.max()),
        "period_s": robot.period_s,
    }


@dataclass(frozen=True)
class EstopTrial:
    """One simulated e-stop: when (s after the imaging hold), the fastest arm joint's speed
    then (rad/s), the time until both arm joints are below 1 % of their velocity limits, the
    time until the stage is below 1 % of its speed limit, and the zero-command latency (s)."""

    at_s: float
    joint_speed_rad_s: float
    joints_stop_s: float
    stage_stop_s: float
    zero_command_s: float


def estop_sweep(
    config: RobotConfig, n: int = 12, targets: np.ndarray = TARGETS_M, dt_s: float = 0.0005
) -> list[EstopTrial]:
    """Simulated-time e-stops at ``n`` moments spread over the whole approach (stage, align,
    line in) to each target. The drives' braking (peak torque, inertia) sets the stopping
    times; the loop only has to command zero, which :meth:`Robot.estop` does at once."""
    out = []
    j_lim = 0.01 * np.asarray(config.arm.velocity_limit_rad_s)
    s_lim = 0.01 * config.stage.max_speed_m_s
    for target in targets:
        robot, _ = make_sim_robot(config, [upright_stalk(target)])
        segs = plan_approach(config, robot.read_state(), target)[1:]
        moving = sum(seg.duration_s for seg in segs)
        for k in range(n):
            robot, sim = make_sim_robot(config, [upright_stalk(target)])
            robot.activate()
            at = (k + 0.5) / n * moving
            t0 = robot.clock.now()
            while (t := robot.clock.now() - t0) < at:
                for seg in segs:
                    if t < seg.duration_s or seg is segs[-1]:
                        break
                    t -= seg.duration_s
                robot.q_ref, robot.qd_ref = seg.sample(min(t, seg.duration_s))
                robot.tick()
            speed = float(np.abs(sim.qd[1:]).max())
            t_e = robot.clock.now()
            robot.estop("benchmark")
            zero = next((tc for tc, v in sim.command_log() if tc >= t_e and not v.any()), np.inf)
            t_joints = t_stage = np.inf
            while robot.clock.now() - t_e < 1.0 and not np.isfinite(max(t_joints, t_stage)):
                robot.clock.advance(dt_s)
                jf, sf = sim.joints.feedback(0.01), sim.stage.feedback(0.01)
                now = robot.clock.now() - t_e
                if np.isinf(t_joints) and (np.abs(jf.velocity_rad_s) < j_lim).all():
                    t_joints = now
                if np.isinf(t_stage) and abs(sf.velocity_m_s) < s_lim:
                    t_stage = now
            out.append(EstopTrial(at, speed, t_joints, t_stage, zero - t_e))
    return out
