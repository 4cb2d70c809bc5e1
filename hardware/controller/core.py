"""The controller: the robot's 250 Hz loop on a thread of its own, one motion at a time.

The loop never stops: between motions it still reads the feedback, lets the supervisor watch
it and commands zero, so its period is the same idle or busy, and its health
(:class:`hardware.controller.loop_stats.LoopStats`) covers both. A motion (a drive along the
row, the mast camera's sweep, a jog, the penetrometer routine) is accepted or refused at once,
with the reason, then runs inside the loop; its progress and its end go to the client that
asked. The e-stop, the heartbeat and the reset come from the connection's thread and reach the
supervisor at once, whatever the loop runs: an e-stop latches and commands zero velocity before
it returns.

The control thread runs under SCHED_FIFO where the system permits it (a warning says when it
does not), and the process switches threads every half millisecond, so the connection thread
cannot hold the loop back for long.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hardware.clock import realtime_priority
from hardware.controller.field import FieldGeometry, planar_pose
from hardware.controller.protocol import Jog, Measure, Move, Sweep, pack_array
from hardware.penetrometer import RoutinePlan, plan_routine, run_routine
from hardware.robot import Robot
from hardware.supervisor import State
from hardware.trajectory import joint_move
from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, report

log = logging.getLogger("stalkbot.controller")

DRIVE_SPEED_M_S = 0.5
"""The platform's speed along the row (thesis 6.1.1: 0.5 m/s while imaging at 5 Hz)."""
STATE_RATE_HZ = 50.0
"""State snapshots a second sent to every client."""
PROGRESS_RATE_HZ = 10.0
"""A motion's progress messages a second at most (and always its last)."""
LOOP_SUMMARY_EVERY = 10
"""The loop's percentiles are worked out every this many state messages (5 a second)."""
REALTIME_PRIORITY = 50
"""SCHED_FIFO priority of the control thread: above every ordinary process."""

MotionCommand = Move | Sweep | Jog | Measure
Publish = Callable[[dict[str, Any]], None]


@dataclass
class Motion:
    """A motion accepted from a client: its command, who asked (``owner``, whose link closing
    stops it), where its progress and end go (``send``), and its cancel flag."""

    command: MotionCommand
    name: str
    owner: object
    send: Publish
    plan: RoutinePlan | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    last_progress_s: float = 0.0

    def progress(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self.last_progress_s >= 1.0 / PROGRESS_RATE_HZ or fraction >= 1.0:
            self.last_progress_s = now
            self.send(
                {
                    "type": "progress",
                    "id": self.command.id,
                    "fraction": round(fraction, 4),
                    "message": message[:200],
                }
            )


class Controller:
    """The robot's controller (module docstring). ``broadcast`` sends a message to every
    connected client (state snapshots, supervisor events); set it before :meth:`start`."""

    def __init__(self, robot: Robot, *, sim: Any = None, backend: str = "sim") -> None:
        self.robot = robot
        self.sim = sim
        self.backend = backend
        self.config = robot.config
        self.supervisor = robot.supervisor
        self.field: FieldGeometry | None = None
        self.pose = planar_pose(0.0)
        self.broadcast: Publish = lambda message: None
        self.realtime = False
        self._lock = threading.Lock()
        self._pending: Motion | None = None
        self._busy: Motion | None = None
        self._closing = threading.Event()
        self._stopped = threading.Event()
        self._events_sent = 0
        self._ticks = 0
        self._loop_summary: dict[str, Any] = robot.loop.summary().to_dict()
        self._state_every = max(1, round(1.0 / (STATE_RATE_HZ * robot.period_s)))
        robot.on_tick = self._after_tick
        self._thread = threading.Thread(target=self._run, name="stalkbot-control", daemon=True)

    # -- life ---------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def close(self, reason: str = "the controller is stopping") -> None:
        """E-stop, let the loop bring the machine to rest, then stop the loop."""
        self.estop(reason)
        if self._busy is not None:
            self._busy.cancel.set()
        self._closing.set()
        self._thread.join(timeout=10)
        if self.sim is not None:
            self.sim.close()

    @property
    def busy(self) -> str | None:
        motion = self._busy or self._pending
        return None if motion is None else motion.name

    # -- from the connection's thread ---------------------------------------------------------

    def estop(self, detail: str) -> float:
        """Latch the e-stop and command zero now; returns when it latched (monotonic s)."""
        self.robot.estop(detail)
        return time.monotonic()

    def heartbeat(self) -> None:
        self.supervisor.heartbeat()

    def reset(self) -> None:
        """Leave an e-stop or a fault; refused while a motion still runs."""
        if self.busy is not None:
            raise StalkbotError(f"the robot is still running {self.busy}; e-stop it first")
        self.supervisor.reset()

    def submit(self, command: MotionCommand, owner: object, send: Publish) -> None:
        """Accept ``command`` to run next on the loop, or raise :class:`StalkbotError` with why
        not (stopped, busy, outside its limits): nothing moves then."""
        state = self.supervisor.state
        if state in (State.ESTOPPED, State.FAULT):
            why = self.supervisor.fault_name or state.value
            raise StalkbotError(f"the robot is {state.value} ({why}); reset it first")
        if self.busy is not None:
            raise StalkbotError(f"the robot is busy ({self.busy})")
        name, plan = self._check(command)
        with self._lock:
            if self.busy is not None:
                raise StalkbotError(f"the robot is busy ({self.busy})")
            self._pending = Motion(command, name, owner, send, plan)
        # the request that asked for the motion is the operator's first heartbeat
        self.supervisor.heartbeat()

    def cancel(self, motion_id: int, owner: object) -> bool:
        """Ask ``owner``'s motion ``motion_id`` to stop; False if it is not running."""
        with self._lock:
            for motion in (self._pending, self._busy):
                if motion is not None and motion.owner is owner and motion.command.id == motion_id:
                    motion.cancel.set()
                    return True
        return False

    def link_closed(self, owner: object) -> None:
        """``owner``'s connection closed: a motion it started stops (a fault: the client that
        watched over it is gone)."""
        with self._lock:
            pending = self._pending
            if pending is not None and pending.owner is owner:
                self._pending = None
            running = self._busy
        if running is not None and running.owner is owner:
            # the next period commands zero, as for any fault
            self.supervisor.fault("link_lost", f"the client that started {running.name} left")

    def set_field(self, field_: FieldGeometry, x_m: float | None) -> None:
        """Stand the simulated robot in ``field_`` at ``x_m`` along the row (None: where it
        is, kept within the row); refused while a motion runs."""
        if self.sim is None:
            raise StalkbotError("only the simulated robot stands in a twin field")
        if self.busy is not None:
            raise StalkbotError(f"the robot is busy ({self.busy}); wait for it or e-stop it")
        lo, hi = field_.x_range_m
        if x_m is not None and not field_.contains(x_m):
            raise StalkbotError(f"x {x_m:.2f} m is outside the field ({lo:.2f}-{hi:.2f} m)")
        x = float(self.pose[0, 3]) if x_m is None else x_m
        x = min(max(x, lo), hi)
        self.field = field_
        self.place(planar_pose(x, 0.0, 0.0, field_.ground_z(x)))

    def place(self, pose: np.ndarray) -> None:
        """Put the robot at ``pose`` (T_world_robot) and the field's stalks and leaves near it
        into the simulation, in the robot frame."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise StalkbotError("a pose is a 4x4 matrix of finite numbers")
        if self.sim is not None and self.field is not None:
            stalks, leaves = self.field.near(pose)
            self.sim.set_scene(stalks, leaves)
        self.pose = pose

    # -- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        with realtime_priority(REALTIME_PRIORITY) as realtime:
            self.realtime = realtime
            if not realtime:
                log.warning(
                    "the control loop runs at normal priority (SCHED_FIFO needs root or "
                    "CAP_SYS_NICE): a busy machine can delay its periods"
                )
            while not self._closing.is_set():
                with self._lock:
                    motion, self._pending = self._pending, None
                    self._busy = motion
                if motion is None:
                    self.robot.tick()
                    continue
                self._run_motion(motion)
            self.robot.wind_down(0.2)
        self._stopped.set()

    def _run_motion(self, motion: Motion) -> None:
        reply: dict[str, Any] = {"type": "done", "id": motion.command.id}
        try:
            result = self._body(motion, CancelToken(motion.cancel))
            reply.update(ok=True, result=result)
        except Cancelled as exc:
            reply.update(ok=False, kind="cancelled", error=str(exc) or "cancelled")
        except StalkbotError as exc:
            reply.update(ok=False, kind="stopped", error=str(exc))
        except Exception as exc:  # a bug must not end the loop: stop the robot, say so
            log.exception("motion %s failed", motion.name)
            self.robot.estop(f"internal error in {motion.name}")
            reply.update(ok=False, kind="stopped", error=f"internal error: {exc!r}")
        finally:
            with self._lock:
                self._busy = None
        motion.send(reply)

    def _after_tick(self) -> None:
        """After each period: new supervisor events at once, the state every few periods."""
        events = self.supervisor.events
        if len(events) > self._events_sent:
            for e in events[self._events_sent :]:
                self.broadcast({"type": "event", **e.to_dict()})
            self._events_sent = len(events)
        self._ticks += 1
        if self._ticks % self._state_every == 0:
            if self._ticks % (LOOP_SUMMARY_EVERY * self._state_every) == self._state_every:
                self._loop_summary = self.robot.loop.summary().to_dict()
            self.broadcast(self.snapshot())

    def snapshot(self) -> dict[str, Any]:
        """The robot now, as a ``state`` message (joints, pose, field, the loop's health)."""
        r, sup, sim = self.robot, self.supervisor, self.sim
        pose = self.pose
        return {
            "type": "state",
            "state": sup.state.value,
            "fault": sup.fault_name,
            "fault_detail": sup.fault_detail,
            "busy": self.busy,
            "q": [_finite_or_none(v) for v in r.q],
            "qd": [_finite_or_none(v) for v in r.qd],
            "x_m": float(pose[0, 3]),
            "y_m": float(pose[1, 3]),
            "z_m": float(pose[2, 3]),
            "yaw_rad": float(math.atan2(pose[1, 0], pose[0, 0])),
            "plunger_m": None if sim is None else float(sim.p),
            "force_n": None if sim is None else float(sim.needle_force),
            "gripping": None if sim is None else bool(sim.gripping),
            "field_dataset_id": None if self.field is None else self.field.dataset_id,
            "heartbeat_age_s": round(sup.heartbeat_age_s(), 3),
            "loop": {**self._loop_summary, "realtime_priority": self.realtime},
            "backend": self.backend,
            "t": time.time(),
            "t_monotonic_s": time.monotonic(),
        }

    # -- the motions --------------------------------------------------------------------------

    def _check(self, command: MotionCommand) -> tuple[str, RoutinePlan | None]:
        """The motion's name (and a routine's plan, made here so that the loop need not stop
        to plan), once its command is within limits (else StalkbotError)."""
        x = float(self.pose[0, 3])
        if isinstance(command, Move):
            self._check_in_field(command.x_m)
            return f"drive to x {command.x_m:.2f} m", None
        if isinstance(command, Sweep):
            self._check_in_field(x + command.distance_m)
            return f"capture sweep from x {x:.2f} m", None
        if isinstance(command, Jog):
            self._check_jog(command.joint, command.delta)
            return f"jog joint {command.joint}", None
        q_now = self.robot.q.copy()
        if not np.isfinite(q_now).all():
            raise StalkbotError("the arm has no valid feedback: the routine is refused")
        return "penetrometer routine", plan_routine(
            self.config, q_now, np.asarray(command.target_robot_m)
        )

    def _check_in_field(self, x_m: float) -> None:
        if self.field is not None and not self.field.contains(x_m):
            lo, hi = self.field.x_range_m
            raise StalkbotError(f"x {x_m:.2f} m is outside the field ({lo:.2f}-{hi:.2f} m)")

    def _check_jog(self, joint: int, delta: float) -> None:
        arm, stage = self.config.arm, self.config.stage
        lo = (stage.min_z_m, arm.theta1_min_rad, arm.theta2_min_rad)[joint]
        hi = (stage.max_z_m, arm.theta1_max_rad, arm.theta2_max_rad)[joint]
        now = float(self.robot.q[joint])
        if not math.isfinite(now):
            raise StalkbotError(f"joint {joint} has no valid feedback: the jog is refused")
        if not lo <= now + delta <= hi:
            unit = "m" if joint == 0 else "rad"
            raise StalkbotError(
                f"joint {joint} would go to {now + delta:.3f} {unit}, outside {lo:.3f}-{hi:.3f}"
            )

    def _body(self, motion: Motion, cancel: CancelToken) -> Any:
        command, progress = motion.command, motion.progress
        if isinstance(command, Move):
            return {"x_m": self._drive(command.x_m, progress, cancel)}
        if isinstance(command, Sweep):
            x0 = float(self.pose[0, 3])
            return {"x_m": [x0, self._drive(x0 + command.distance_m, progress, cancel)]}
        if isinstance(command, Jog):
            return {"q": self._jog(command.joint, command.delta, progress, cancel)}
        return self._measure(command, motion.plan, progress, cancel)

    def _drive(self, x_goal: float, progress: ProgressCallback, cancel: CancelToken) -> float:
        """Drive along the row (heading and offset kept) to ``x_goal`` at the platform's speed,
        the loop running; an e-stop, a fault, a silent operator or a cancel stops it where it
        is, which raises, naming where and why. Returns where it ended."""
        r, sup = self.robot, self.supervisor
        timeout = self.config.supervisor.heartbeat_timeout_s
        start = self.pose.copy()
        x0 = float(start[0, 3])
        distance = x_goal - x0
        duration = abs(distance) / DRIVE_SPEED_M_S
        t0 = r.clock.now()
        x, stopped = x0, ""
        while (elapsed := r.clock.now() - t0) < duration:
            if cancel.cancelled:
                stopped = "cancelled"
                break
            if sup.state in (State.ESTOPPED, State.FAULT):
                stopped = sup.fault_name or sup.state.value
                break
            if (age := sup.heartbeat_age_s()) > timeout:
                sup.fault("heartbeat_timeout", f"no operator heartbeat for {age:.3f} s")
                stopped = "operator heartbeat lost during the drive"
                break
            x = x0 + math.copysign(min(abs(distance), elapsed * DRIVE_SPEED_M_S), distance)
            self.pose[0, 3] = x
            report(progress, elapsed / max(duration, 1e-9), f"driving, x {x:.2f} m")
            r.tick()
        else:
            x = x_goal
        pose = start.copy()
        pose[0, 3] = x
        if self.field is not None:
            pose[2, 3] = self.field.ground_z(x)
        self.place(pose)
        if stopped == "cancelled":
            raise Cancelled(f"drive cancelled at x {x:.2f} m")
        if stopped:
            raise StalkbotError(f"the drive stopped at x {x:.2f} m: {stopped}")
        return x

    def _jog(
        self, joint: int, delta: float, progress: ProgressCallback, cancel: CancelToken
    ) -> list[float]:
        r = self.robot
        r.activate()
        q0 = r.read_state()
        q1 = q0.copy()
        q1[joint] += delta
        try:
            ok = r.follow(joint_move("jog", self.config, q0, q1), progress=progress, cancel=cancel)
        finally:
            r.stop()
        if not ok:
            raise StalkbotError(f"the jog stopped: {self._why_stopped()}")
        return [float(v) for v in r.read_state()]

    def _measure(
        self,
        command: Measure,
        plan: RoutinePlan | None,
        progress: ProgressCallback,
        cancel: CancelToken,
    ) -> Callable[[], dict[str, Any]]:
        """The routine; its reading is turned into the message's JSON off the loop (the
        connections' thread calls what this returns)."""
        target = np.asarray(command.target_robot_m)
        try:
            reading = run_routine(self.robot, target, progress=progress, cancel=cancel, plan=plan)
        except Cancelled:
            self.robot.stop()
            raise

        def as_json() -> dict[str, Any]:
            arrays = ("force_trace_n", "trace_t_s", "joint_t_s", "joint_q")
            out: dict[str, Any] = reading.model_dump(mode="json", exclude=set(arrays))
            out["arrays"] = {name: pack_array(getattr(reading, name)) for name in arrays}
            return out

        return as_json

    def _why_stopped(self) -> str:
        sup = self.supervisor
        name = sup.fault_name or sup.state.value
        return f"{name}: {sup.fault_detail}" if sup.fault_detail else name


def _finite_or_none(v: float) -> float | None:
    """A joint value for JSON: None where there is no valid feedback."""
    return float(v) if math.isfinite(v) else None
