"""The automated penetrometer routine (thesis sections 4.4-4.6, Figure 4.4).

Approach (hold, stage, align, line in), close the fingers until the v-block circuit closes and
read the stalk's diameter from the plunger encoder at that moment, drive the needle while the
load cell is sampled (2 kHz in simulation), detect the puncture and the peak force, retract,
open, line out, home. Returns a :class:`Reading`. A fault at any point stops the routine with
zero velocity commanded and the supervisor in fault; the reading says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from hardware import kinematics as kin
from hardware.config import RobotConfig
from hardware.robot import Phase, Robot
from hardware.trajectory import Segment, plan_approach, plan_return
from pipeline.errors import Cancelled
from pipeline.progress import CancelToken, ProgressCallback, check, report

Outcome = Literal["measured", "missed", "fault"]
WIND_DOWN_S = 0.5
JOINT_NAMES = ("stage_z", "theta1", "theta2")
"""The arm's joints in the order of a joint vector: the linear stage (m) and the two revolute
joints (rad)."""


class Reading(BaseModel):
    """One automated penetrometer reading (forces in N, lengths in m, times in s)."""

    outcome: Outcome
    reason: str = ""
    stalk: int | None = None
    target_m: tuple[float, float, float]
    diameter_m: float | None = None
    peak_force_n: float | None = None
    force_trace_n: list[float] = Field(default_factory=list)
    trace_t_s: list[float] = Field(default_factory=list)
    time_s: float = 0.0
    time_to_target_s: float | None = None
    arm_pose: list[float] = Field(default_factory=list, description="(z, theta1, theta2)")
    joint_t_s: list[float] = Field(
        default_factory=list, description="control-period times, on the trace's clock"
    )
    joint_q: list[list[float]] = Field(
        default_factory=list, description="measured (z m, theta1 rad, theta2 rad) per time"
    )
    phases: list[dict[str, object]] = Field(default_factory=list)
    events: list[dict[str, object]] = Field(default_factory=list)
    final_state: dict[str, list[float]] = Field(default_factory=dict)

    def summary(self) -> dict[str, object]:
        """The JSON of ``stalkbot arm simulate`` (issue 7)."""
        return {
            "outcome": self.outcome,
            "time_s": self.time_s,
            "diameter_m": self.diameter_m,
            "peak_force_n": self.peak_force_n,
            "phases": self.phases,
            "events": self.events,
            "final_state": self.final_state,
        }


class _Run:
    """State of one routine run."""

    def __init__(self, robot: Robot, target: np.ndarray) -> None:
        self.robot = robot
        self.target = target
        self.t0 = robot.clock.now()
        self.diameter: float | None = None
        self.peak: float | None = None
        self.trace_t: np.ndarray = np.zeros(0)
        self.trace_f: np.ndarray = np.zeros(0)
        self.reason = ""
        self.contact_p = 0.0

    def phase(self, name: str) -> int:
        now = self.robot.clock.now()
        self.robot.phases.append(Phase(name, now, now))
        return len(self.robot.phases) - 1

    def end(self, idx: int) -> None:
        self.robot.phases[idx].t_end = self.robot.clock.now()

    def timed_out(self, t_start: float) -> bool:
        return self.robot.clock.now() - t_start > self.robot.config.penetrometer.phase_timeout_s


def _plunger_to(
    run: _Run, name: str, target_p: float, speed: float, cancel: CancelToken | None
) -> bool:
    """Move the plunger back to ``target_p`` (retract / open)."""
    r, idx = run.robot, run.phase(name)
    t_start = r.clock.now()
    ok = True
    while True:
        check(cancel)
        fb = r.backend.plunger.feedback(r.config.supervisor.feedback_timeout_s)
        if fb is None or fb.position_m <= target_p + 1e-5 or run.timed_out(t_start):
            break
        r.plunger_velocity_m_s = -speed
        if not r.tick():
            ok = False
            break
    r.plunger_velocity_m_s = 0.0
    run.end(idx)
    return ok


def _close(run: _Run, cancel: CancelToken | None) -> Outcome | None:
    """Close until the v-block circuit closes; None on success (diameter set)."""
    r, cfg = run.robot, run.robot.config
    g, pp = cfg.gripper, cfg.penetrometer
    idx = run.phase("close")
    t_start = r.clock.now()
    still_since: float | None = None
    shut = g.open_gap_m / g.gap_per_travel
    outcome: Outcome | None = None
    while True:
        check(cancel)
        r.plunger_velocity_m_s = pp.close_speed_m_s
        if not r.tick():
            outcome = "fault"
            break
        now = r.clock.now()
        if run.timed_out(t_start):
            r.supervisor.fault("gripper_timeout", "the gripper did not close in time")
            outcome = "fault"
            break
        fb = r.backend.plunger.feedback(cfg.supervisor.feedback_timeout_s)
        if fb is None:
            continue
        if r.backend.vblock.closed():
            # The switch closed somewhere in the last period: take the middle of it.
            p = fb.position_m - 0.5 * max(fb.velocity_m_s, 0.0) * r.period_s - g.switch_travel_m
            run.contact_p = p
            run.diameter = g.open_gap_m - g.gap_per_travel * p
            if run.diameter < pp.min_stalk_diameter_m:
                outcome = "missed"
                run.reason = f"gripped something {run.diameter * 1000:.1f} mm thick: not a stalk"
            break
        if fb.position_m >= shut - 2 * g.encoder_resolution_m:
            outcome, run.reason = "missed", "the fingers closed on nothing"
            break
        # Blocked before the fingers shut with the circuit open: the v-block cannot slide.
        moving = abs(fb.velocity_m_s) >= pp.plunger_stall_speed_m_s
        if moving or now - t_start < pp.plunger_stall_time_s:
            still_since = None
        elif still_since is None:
            still_since = now
        if still_since is not None and now - still_since >= pp.plunger_stall_time_s:
            r.supervisor.fault("vblock_stuck", "plunger blocked on a stalk, v-block circuit open")
            outcome = "fault"
            break
    r.plunger_velocity_m_s = 0.0
    run.end(idx)
    return outcome


def _needle(run: _Run, cancel: CancelToken | None) -> Outcome | None:
    """Drive the needle, watching the force for the puncture (the force falling by
    ``puncture_drop_fraction`` from its peak); None on success."""
    r, cfg = run.robot, run.robot.config
    g, pp = cfg.gripper, cfg.penetrometer
    idx = run.phase("needle")
    r.start_recording()
    seen = 0
    peak, low_after_peak = -np.inf, np.inf
    t_start = r.clock.now()
    p_end = run.contact_p + g.switch_travel_m + g.needle_standoff_m + g.needle_length_m
    punctured_at: float | None = None
    outcome: Outcome | None = None
    while True:
        check(cancel)
        r.plunger_velocity_m_s = pp.needle_speed_m_s
        if not r.tick():
            outcome = "fault"
            break
        for _, f in r.recorded(seen):
            i = int(np.argmax(f))
            if f[i] > peak:
                peak, low_after_peak = float(f[i]), float(f[i:].min())
            else:
                low_after_peak = min(low_after_peak, float(f.min()))
            seen += 1
        fb = r.backend.plunger.feedback(cfg.supervisor.feedback_timeout_s)
        pos = fb.position_m if fb is not None else np.nan
        if (
            punctured_at is None
            and peak >= pp.min_peak_force_n
            and low_after_peak < (1 - pp.puncture_drop_fraction) * peak
        ):
            punctured_at, run.peak = pos, peak
        if punctured_at is not None and pos >= punctured_at + pp.after_puncture_m:
            break
        if pos >= p_end - 2 * g.encoder_resolution_m:
            outcome, run.reason = "missed", "needle at full depth without a puncture"
            break
        if run.timed_out(t_start):
            outcome, run.reason = "missed", "no puncture within the timeout"
            break
    r.plunger_velocity_m_s = 0.0
    run.trace_t, run.trace_f = r.stop_recording()
    run.end(idx)
    return outcome


@dataclass(frozen=True)
class RoutinePlan:
    """The routine's motions on one target, planned from the arm's joints ``q_start``: the
    approach, the joints at the target and the way back."""

    target: np.ndarray
    q_start: np.ndarray
    approach: list[Segment]
    q_target: np.ndarray
    back: list[Segment]


def plan_routine(config: RobotConfig, q_start: np.ndarray, target: np.ndarray) -> RoutinePlan:
    """Plan the routine on ``target`` (robot frame, m) from ``q_start``; raises
    :class:`hardware.kinematics.Unreachable` for a target the arm cannot reach. Planning takes
    milliseconds, so a controller plans before it hands the routine to its loop."""
    t = np.asarray(target, dtype=np.float64).reshape(3)
    q0 = np.asarray(q_start, dtype=np.float64).reshape(3)
    approach = plan_approach(config, q0, t)
    q_target = kin.solve(config.arm, config.stage, t)
    return RoutinePlan(t, q0, approach, q_target, plan_return(config, q_target, t))


PLAN_START_TOLERANCE = 1e-3
"""How far (m or rad) the arm may be from a plan's start for the plan to still hold."""


def run_routine(
    robot: Robot,
    target: np.ndarray,
    *,
    stalk: int | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    plan: RoutinePlan | None = None,
) -> Reading:
    """Run the whole routine on ``target`` (robot frame, m), on ``plan`` if it was planned
    already from where the arm is. Raises :class:`hardware.kinematics.Unreachable` before any
    motion for a bad target."""
    cfg = robot.config
    t = np.asarray(target, dtype=np.float64).reshape(3)
    q_now = robot.read_state()
    if (
        plan is None
        or not np.allclose(plan.q_start, q_now, atol=PLAN_START_TOLERANCE)
        or not np.allclose(plan.target, t)
    ):
        plan = plan_routine(cfg, q_now, t)  # refuses bad targets: nothing has moved
    approach, q_target, back = plan.approach, plan.q_target, plan.back
    run = _Run(robot, t)
    first_phase, first_event = len(robot.phases), len(robot.supervisor.events)
    robot.activate()
    robot.start_joint_recording()
    try:
        outcome, time_to_target = _sequence(run, approach, back, progress, cancel)
    except Cancelled:
        robot.stop()
        raise
    finally:
        joint_t, joint_q = robot.stop_joint_recording()
    if outcome == "fault":
        # the fault is the reason, even after a phase that had found another (a miss)
        sup = robot.supervisor
        name = sup.fault_name or "fault"
        run.reason = f"{name}: {sup.fault_detail}" if sup.fault_detail else name
        robot.wind_down(WIND_DOWN_S)
    else:
        robot.stop()
    report(progress, 1.0, outcome)
    sup = robot.supervisor
    # Built from the routine's own values, which need no validation: validating the traces'
    # thousands of floats would hold the control loop for milliseconds after every routine.
    return Reading.model_construct(
        outcome=outcome,
        reason=run.reason,
        stalk=stalk,
        target_m=(float(t[0]), float(t[1]), float(t[2])),
        diameter_m=run.diameter,
        peak_force_n=run.peak if outcome == "measured" else None,
        force_trace_n=np.asarray(run.trace_f, dtype=np.float64).tolist(),
        trace_t_s=np.asarray(run.trace_t, dtype=np.float64).tolist(),
        time_s=robot.clock.now() - run.t0,
        time_to_target_s=time_to_target,
        arm_pose=[float(v) for v in q_target],
        joint_t_s=joint_t.tolist(),
        joint_q=joint_q.tolist(),
        phases=[
            {"name": p.name, "t_start": p.t_start - run.t0, "t_end": p.t_end - run.t0}
            for p in robot.phases[first_phase:]
        ],
        events=[{**e.to_dict(), "t_s": e.t_s - run.t0} for e in sup.events[first_event:]],
        final_state=robot.final_state(),
    )


def _sequence(
    run: _Run,
    approach: list[Segment],
    back: list[Segment],
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> tuple[Outcome, float | None]:
    r, g = run.robot, run.robot.config.gripper
    steps = len(approach) + len(back) + 4
    t_move = r.clock.now()

    def part(i: int) -> ProgressCallback:
        return lambda f, m: report(progress, (i + f) / steps, m)

    for i, seg in enumerate(approach):
        if not r.follow(seg, progress=part(i), cancel=cancel):
            return "fault", None
        if seg.name == "hold":
            t_move = r.clock.now()
    time_to_target = r.clock.now() - t_move
    report(progress, len(approach) / steps, "close")
    result = _close(run, cancel)
    if result is None:
        report(progress, (len(approach) + 1) / steps, "needle")
        result = _needle(run, cancel)
        if result == "fault":
            return "fault", time_to_target
        contact = run.contact_p
        if not _plunger_to(run, "retract", contact, g.max_speed_m_s, cancel):
            return "fault", time_to_target
    elif result == "fault":
        return "fault", time_to_target
    if not _plunger_to(run, "open", 0.0, g.max_speed_m_s, cancel):
        return "fault", time_to_target
    for i, seg in enumerate(back, start=steps - len(back)):
        if not r.follow(seg, progress=part(i), cancel=cancel):
            return "fault", time_to_target
    return (result or "measured"), time_to_target
