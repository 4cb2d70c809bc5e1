"""The server's one robot: a control thread that owns the controller and its supervisor, runs
one motion at a time, and publishes state snapshots.

Between motions the thread reads the robot's state at ``idle_rate_hz`` (enough for the state
stream; nothing moves). A motion (a drive along the row, a penetrometer routine) is handed to
the thread, which runs it in the 250 Hz loop of :class:`hardware.robot.Robot` while the caller
(a job on a server thread) waits for it. The e-stop, reset and heartbeat go straight to the
supervisor from any thread: an e-stop commands zero velocity at once, whatever runs. Operators'
clients send heartbeats; a motion whose operator falls silent stops (the supervisor's
watchdog, and the drive's own check).

The simulated backend stands in a twin field: the field's stalks (and leaves) are placed in
the robot frame from the robot's pose along the row, so a grasp aimed at a stalk grips it and a
poorly aimed one misses or closes on a leaf.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hardware.clock import RealClock
from hardware.config import RobotConfig
from hardware.robot import Robot
from hardware.sim.stalks import LeafGeometry, StalkGeometry
from hardware.supervisor import State
from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, report

log = logging.getLogger("stalkbot.robot")

F64 = NDArray[np.float64]

DRIVE_SPEED_M_S = 0.5
"""The platform's speed along the row (thesis 6.1.1: 0.5 m/s while imaging at 5 Hz)."""
IDLE_RATE_HZ = 50.0
"""State refresh between motions: the state stream runs at up to 50 Hz."""


FIELD_MARGIN_M = 1.5
"""Stalks and leaves further than this along the row from the robot are left out of the
simulation: the arm reaches about 0.6 m."""


@dataclass
class TwinField:
    """The field the simulated robot stands in (world frame, metres): the dataset it came from,
    its camera profile, its stalks (with radius and rind strength), leaf centre lines, the
    ground's height and the row's length."""

    dataset_id: int
    profile: str
    stalks: list[Any]
    leaves: list[F64] = field(default_factory=list)
    ground_z: Callable[[float, float], float] = lambda x, y: 0.0
    x_range_m: tuple[float, float] = (0.0, 0.0)


def load_twin_field(dataset_id: int, root: Path) -> TwinField:
    """The field of the twin dataset in ``root``: its truth stalks, and its leaves and ground
    grown again from the manifest (the truth does not keep them)."""
    from pipeline.twin.dataset import load_dataset
    from pipeline.twin.generate import regrow_field

    ds = load_dataset(root)
    if ds.manifest.truth is None:
        raise StalkbotError(f"dataset {dataset_id} has no truth: it is not a twin field")
    grown = regrow_field(ds)
    ground = grown.ground
    return TwinField(
        dataset_id=dataset_id,
        profile=ds.manifest.profile,
        stalks=list(ds.truth.stalks),
        leaves=[np.asarray(leaf.centers, dtype=np.float64) for leaf in grown.leaves],
        ground_z=lambda x, y: float(ground.height(x, y)),
        x_range_m=(float(grown.x_range_m[0]), float(grown.x_range_m[1])),
    )


def planar_pose(x_m: float, y_m: float = 0.0, yaw_rad: float = 0.0, z_m: float = 0.0) -> F64:
    """T_world_robot of a robot at (x, y) heading ``yaw`` with its frame at height ``z``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0, x_m], [s, c, 0, y_m], [0, 0, 1, z_m], [0, 0, 0, 1.0]])


class RobotService:
    """The robot behind the API (module docstring)."""

    def __init__(self, robot: Robot, *, sim: Any = None) -> None:
        self.robot = robot
        self.sim = sim
        self.config: RobotConfig = robot.config
        self.field: TwinField | None = None
        self.pose = planar_pose(0.0)
        self._lock = threading.RLock()
        self._pending: list[tuple[Callable[[Robot], Any], Future[Any], str]] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._busy: str | None = None
        self._snapshot: dict[str, Any] = {}
        self._snapshot_json = "{}"
        self._last_heartbeat = time.monotonic()
        self._events_seen = 0
        self.on_events: Callable[[list[dict[str, Any]]], None] | None = None
        self._thread = threading.Thread(target=self._loop, name="stalkbot-robot", daemon=True)

    @classmethod
    def simulated(cls, config: RobotConfig | None = None, seed: int = 0) -> RobotService:
        """The simulated robot in real time (the default backend), at home, in no field yet."""
        from hardware.sim.backend import SimRobot

        cfg = config or RobotConfig()
        clock = RealClock(spin_s=0.0)
        sim = SimRobot(cfg, clock, [], seed=seed)
        return cls(Robot(sim, cfg, clock, auto_heartbeat=False), sim=sim)

    # -- life ---------------------------------------------------------------------------------

    def start(self) -> None:
        self._refresh()
        self._thread.start()

    def close(self) -> None:
        self.estop("the server is stopping")
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        if self.sim is not None:
            self.sim.close()

    # -- commands from any thread -------------------------------------------------------------

    def estop(self, detail: str = "") -> None:
        """Latch the e-stop and command zero velocity now, whatever runs."""
        self.robot.estop(detail)
        self._refresh()

    def reset(self) -> None:
        """Leave an e-stop or fault (back to inactive); refused while a motion still runs."""
        if self._busy is not None:
            raise StalkbotError(f"the robot is still running {self._busy}; e-stop it first")
        self.robot.supervisor.reset()
        self._refresh()

    def heartbeat(self) -> None:
        self._last_heartbeat = time.monotonic()
        self.robot.heartbeat()

    def heartbeat_age_s(self) -> float:
        return time.monotonic() - self._last_heartbeat

    def state(self) -> dict[str, Any]:
        """The latest state snapshot (refreshed by the control thread)."""
        with self._lock:
            return dict(self._snapshot)

    def state_json(self) -> str:
        """The latest snapshot as JSON text, encoded once per refresh for every reader."""
        with self._lock:
            return self._snapshot_json

    # -- motions on the control thread --------------------------------------------------------

    def run(self, name: str, motion: Callable[[Robot], Any], timeout_s: float = 300.0) -> Any:
        """Run ``motion(robot)`` on the control thread (one at a time) and return its result;
        refused at once while the robot is e-stopped or faulted."""
        state = self.robot.supervisor.state
        if state in (State.ESTOPPED, State.FAULT):
            why = self.robot.supervisor.fault_name or state.value
            raise StalkbotError(f"the robot is {state.value} ({why}); reset it first")
        done: Future[Any] = Future()
        with self._lock:
            if self._busy is not None or self._pending:
                raise StalkbotError(f"the robot is busy ({self._busy or self._pending[0][2]})")
            self._pending.append((motion, done, name))
        self._wake.set()
        return done.result(timeout=timeout_s)

    def _loop(self) -> None:
        period = 1.0 / IDLE_RATE_HZ
        while not self._stop.is_set():
            with self._lock:
                job = self._pending.pop(0) if self._pending else None
            if job is None:
                self._refresh()
                self._wake.wait(period)
                self._wake.clear()
                continue
            motion, done, name = job
            self._busy = name
            self._refresh()
            try:
                done.set_result(motion(self.robot))
            except BaseException as exc:  # handed to the waiting job, which reports it
                done.set_exception(exc)
            finally:
                self._busy = None
                self._refresh()

    def _refresh(self) -> None:
        """Read the robot and publish a snapshot; pass new supervisor events on."""
        q = self.robot.read_state()
        sup = self.robot.supervisor
        events = sup.events[self._events_seen :]
        self._events_seen += len(events)
        x, y = float(self.pose[0, 3]), float(self.pose[1, 3])
        snap = {
            "state": sup.state.value,
            "fault": sup.fault_name,
            "busy": self._busy,
            "q": [float(v) for v in q],
            "qd": [float(v) for v in self.robot.qd],
            "x_m": x,
            "y_m": y,
            "yaw_rad": float(math.atan2(self.pose[1, 0], self.pose[0, 0])),
            "plunger_m": None if self.sim is None else float(self.sim.p),
            "force_n": None if self.sim is None else float(self.sim.needle_force),
            "gripping": None if self.sim is None else bool(self.sim.gripping),
            "field_dataset_id": None if self.field is None else self.field.dataset_id,
            "heartbeat_age_s": round(self.heartbeat_age_s(), 3),
            "t": time.time(),
        }
        encoded = json.dumps(snap)
        with self._lock:
            self._snapshot, self._snapshot_json = snap, encoded
        if events and self.on_events is not None:
            self.on_events([e.to_dict() for e in events])

    # -- the field and the drive --------------------------------------------------------------

    def set_field(self, field_: TwinField, x_m: float | None = None) -> None:
        """Stand the simulated robot in ``field_`` at ``x_m`` along the row (default: where it
        is, kept within the row); refused while a motion runs."""
        if self.sim is None:
            raise StalkbotError("only the simulated robot stands in a twin field")
        if self._busy is not None:
            raise StalkbotError(f"the robot is busy ({self._busy}); wait for it or e-stop it")
        lo, hi = field_.x_range_m
        x = float(self.pose[0, 3]) if x_m is None else x_m
        if x_m is not None and not lo <= x_m <= hi:
            raise StalkbotError(f"x {x_m:.2f} m is outside the field ({lo:.2f}-{hi:.2f} m)")
        self.field = field_
        x = min(max(x, lo), hi)
        self.place(planar_pose(x, 0.0, 0.0, float(field_.ground_z(x, 0.0))))

    def place(self, pose: F64) -> None:
        """Put the robot at ``pose`` (T_world_robot) and the field's stalks and leaves near it
        into the simulation, in the robot frame."""
        self.pose = np.asarray(pose, dtype=np.float64)
        if self.sim is not None and self.field is not None:
            from hardware.sim.stalks import from_truth

            x = float(self.pose[0, 3])
            inv = np.linalg.inv(self.pose)
            near = [
                s
                for s in self.field.stalks
                if abs(0.5 * (s.base[0] + s.top[0]) - x) < FIELD_MARGIN_M
            ]
            stalks: list[StalkGeometry] = from_truth(near, inv)
            leaves = [
                LeafGeometry(tuple(map(tuple, (c @ inv[:3, :3].T + inv[:3, 3]).tolist())))
                for c in self.field.leaves
                if len(c) >= 2 and abs(float(c[:, 0].mean()) - x) < FIELD_MARGIN_M
            ]
            with self.sim._lock:
                self.sim.stalks, self.sim.leaves = stalks, leaves
        self._refresh()

    def _drive_along(
        self,
        robot: Robot,
        x_m: float,
        progress: ProgressCallback | None,
        cancel: CancelToken | None,
    ) -> float:
        """On the control thread: drive along the row (the robot's heading and offset kept) to
        ``x_m`` at the platform's speed and return it; an e-stop, a fault or a silent operator
        stops it where it is, which raises, naming where and why."""
        timeout = self.config.supervisor.heartbeat_timeout_s
        start = self.pose.copy()
        x0 = float(start[0, 3])
        distance = x_m - x0
        t0 = time.monotonic()
        duration = abs(distance) / DRIVE_SPEED_M_S
        x, stopped = x0, ""
        while (elapsed := time.monotonic() - t0) < duration:
            if robot.supervisor.state in (State.ESTOPPED, State.FAULT):
                stopped = robot.supervisor.fault_name or robot.supervisor.state.value
                break
            if self.heartbeat_age_s() > timeout:
                stopped = "operator heartbeat lost during the drive"
                robot.estop(stopped)
                break
            if cancel is not None and cancel.cancelled:
                stopped = "cancelled"
                break
            x = x0 + math.copysign(min(abs(distance), elapsed * DRIVE_SPEED_M_S), distance)
            self.pose[0, 3] = x
            report(progress, elapsed / max(duration, 1e-9), f"driving, x {x:.2f} m")
            self._refresh()
            time.sleep(1.0 / IDLE_RATE_HZ)
        else:
            x = x_m
        pose = start.copy()
        pose[0, 3] = x
        if self.field is not None:
            pose[2, 3] = float(self.field.ground_z(x, float(pose[1, 3])))
        self.place(pose)
        if stopped == "cancelled":
            raise Cancelled(f"drive cancelled at x {x:.2f} m")
        if stopped:
            raise StalkbotError(f"the drive stopped at x {x:.2f} m: {stopped}")
        return x

    def _check_in_field(self, x_m: float) -> None:
        if not math.isfinite(x_m):
            raise StalkbotError(f"x must be a finite position along the row in metres, got {x_m}")
        if self.field is not None:
            lo, hi = self.field.x_range_m
            if not lo <= x_m <= hi:
                raise StalkbotError(f"x {x_m:.2f} m is outside the field ({lo:.2f}-{hi:.2f} m)")

    def drive(
        self,
        x_m: float,
        *,
        progress: ProgressCallback | None,
        cancel: CancelToken | None,
        name: str | None = None,
    ) -> float:
        """Drive along the row to ``x_m`` (the arm stays home) as the motion ``name``; returns
        where it ended. An e-stop, a fault or a silent operator stops the drive where it is,
        which raises."""
        self._check_in_field(x_m)
        self.heartbeat()  # the watchdog starts from the request that asked for the drive
        return float(
            self.run(
                name or f"drive to x {x_m:.2f} m",
                lambda robot: self._drive_along(robot, x_m, progress, cancel),
            )
        )

    def sweep(
        self, distance_m: float, *, progress: ProgressCallback | None, cancel: CancelToken | None
    ) -> tuple[float, float]:
        """The mast camera's sweep: drive ``distance_m`` forward along the row, imaging on the
        way (the frames are rendered afterwards, :func:`server.tasks.capture_sweep`). Returns
        (x where it started, x where it ended)."""
        x0 = float(self.pose[0, 3])
        name = f"capture sweep from x {x0:.2f} m"
        return x0, self.drive(x0 + distance_m, progress=progress, cancel=cancel, name=name)

    def check_jog(self, joint: int, delta: float) -> None:
        """Refuse a jog that leaves the joint's limits (or is not one)."""
        if joint not in (0, 1, 2) or not math.isfinite(delta):
            raise StalkbotError("jog a joint 0 (stage, m), 1 or 2 (rad) by a finite amount")
        arm, stage = self.config.arm, self.config.stage
        lo = (stage.min_z_m, arm.theta1_min_rad, arm.theta2_min_rad)[joint]
        hi = (stage.max_z_m, arm.theta1_max_rad, arm.theta2_max_rad)[joint]
        now = float(self.robot.read_state()[joint])
        if not lo <= now + delta <= hi:
            unit = "m" if joint == 0 else "rad"
            raise StalkbotError(
                f"joint {joint} would go to {now + delta:.3f} {unit}, outside {lo:.3f}-{hi:.3f}"
            )

    def jog(
        self,
        joint: int,
        delta: float,
        *,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> list[float]:
        """Move one joint (0 the stage in m, 1 the shoulder, 2 the elbow in rad) by ``delta``
        within its limits; returns the joints where the move ended."""
        from hardware.trajectory import joint_move

        self.check_jog(joint, delta)
        self.heartbeat()

        def motion(robot: Robot) -> list[float]:
            robot.activate()
            q0 = robot.read_state()
            q1 = q0.copy()
            q1[joint] += delta
            try:
                ok = robot.follow(joint_move("jog", self.config, q0, q1), progress=progress,
                                  cancel=cancel)  # fmt: skip
            finally:
                robot.stop()
            if not ok:
                why = robot.supervisor.fault_name or robot.supervisor.state.value
                raise StalkbotError(f"the jog stopped: {why}")
            return [float(v) for v in robot.read_state()]

        return list(self.run(f"jog joint {joint}", motion))

    def measure(
        self,
        target_robot_m: F64,
        *,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> Any:
        """The penetrometer routine on ``target_robot_m`` (robot frame); the reading."""
        from hardware.penetrometer import run_routine

        target = np.asarray(target_robot_m, dtype=np.float64).reshape(3)
        if not np.isfinite(target).all():
            raise StalkbotError("the target must be three finite numbers (metres, robot frame)")
        self.heartbeat()  # the routine's watchdog starts from the request that asked for it

        def motion(robot: Robot) -> Any:
            try:
                return run_routine(robot, target, progress=progress, cancel=cancel)
            except Cancelled:
                robot.stop()
                raise

        return self.run("penetrometer routine", motion)
