"""The server's one robot, as the API sees it: a link to the robot's controller process.

The control loop, the supervisor and the routines run in the controller
(:mod:`hardware.controller`), a child process ``stalkbot serve`` starts (or one started apart,
``stalkbot robot run``, named by ``robot_url``). :class:`RobotService` passes commands on and
keeps what the controller streams: the newest state, and the supervisor's events, which go to
the store's event log without anyone waiting for them. The e-stop and the heartbeat are sent at
once on the caller's own thread; nothing they do touches the database.

A controller that dies is reported at once (the state says ``fault``, ``controller_lost``, and
how its process ended); motions are refused until an operator's reset starts a new one, which
stands in the same field at the pose last seen.

The simulated backend stands in a twin field: the server reads the dataset's truth, leaves and
ground (:func:`load_twin_field`) and sends the controller their geometry.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hardware.config import RobotConfig
from hardware.controller.client import ACK_TIMEOUT_S, ControllerClient, ControllerLost, Motion
from hardware.controller.field import planar_pose
from hardware.controller.process import ControllerProcess
from hardware.controller.protocol import pack_array, unpack_array
from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken, ProgressCallback

log = logging.getLogger("stalkbot.robot")

F64 = NDArray[np.float64]

GROUND_STEP_M = 0.02
"""The ground's height is sent to the controller at this spacing along the row."""
LOST = "controller_lost"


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

    def command(self, x_m: float | None) -> dict[str, Any]:
        """The controller's ``field`` command for this field, the robot at ``x_m``."""
        from hardware.sim.stalks import DEFAULT_RIND_STRENGTH_N

        rows = [
            [*s.base, *s.top, float(s.radius), float(getattr(s, "rind_strength_n", None)
                                                     or DEFAULT_RIND_STRENGTH_N)]
            for s in self.stalks
            if getattr(s, "radius", None)
        ]  # fmt: skip
        leaves = [np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in self.leaves]
        leaves = [c for c in leaves if len(c) >= 2]
        lo, hi = self.x_range_m
        gx = np.arange(lo - 1.0, hi + 1.0 + GROUND_STEP_M, GROUND_STEP_M)
        ground = np.column_stack([gx, [self.ground_z(float(x), 0.0) for x in gx]])
        return {
            "dataset_id": self.dataset_id,
            "profile": self.profile,
            "x_range_m": [lo, hi],
            "stalks": pack_array(np.asarray(rows, dtype=np.float64).reshape(-1, 8)),
            "leaf_points": pack_array(np.concatenate(leaves) if leaves else np.zeros((0, 3))),
            "leaf_sizes": pack_array([len(c) for c in leaves], dtype="<i8"),
            "ground": pack_array(ground),
            "x_m": x_m,
        }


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


def reading_from(result: dict[str, Any]) -> dict[str, Any]:
    """A ``measure`` motion's result with its packed arrays as plain lists (the reading's
    JSON, as :class:`hardware.penetrometer.Reading` dumps it)."""
    out = {k: v for k, v in result.items() if k != "arrays"}
    for name, packed in (result.get("arrays") or {}).items():
        out[name] = unpack_array(packed).tolist()
    return out


class RobotService:
    """The robot behind the API (module docstring). ``on_event`` gets each supervisor event
    (a dict: ``t_s``, ``name``, ``from_state``, ``to_state``, ``detail``)."""

    def __init__(
        self,
        *,
        process: ControllerProcess | None,
        host: str,
        port: int,
        token: str | None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.process = process
        self.host, self.port, self.token = host, port, token
        self.on_event = on_event
        self.field: TwinField | None = None
        self.config = RobotConfig()
        self.backend = "?"
        self.lost: str | None = "not connected yet"
        self._client: ControllerClient | None = None
        self._last_state: dict[str, Any] = {}
        self._encoded: tuple[int, str] = (0, "{}")
        self._restart = threading.Lock()
        self._closing = False
        self.extra_state: Callable[[], dict[str, Any]] = dict
        """Fields the server adds to every state (its event log's backlog and error)."""

    # -- life ---------------------------------------------------------------------------------

    @classmethod
    def start_child(
        cls,
        process: ControllerProcess,
        *,
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ) -> RobotService:
        """The controller ``process`` (launched, or started here), connected."""
        port = process.ready() if process.pid is not None else process.start()
        service = cls(
            process=process, host=process.host, port=port, token=process.token, on_event=on_event
        )
        service.connect()
        return service

    @classmethod
    def connect_to(
        cls,
        url: str,
        token: str | None,
        *,
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ) -> RobotService:
        """The controller already running at ``url`` (``tcp://host:port``), connected."""
        host, port = parse_robot_url(url)
        service = cls(process=None, host=host, port=port, token=token, on_event=on_event)
        service.connect()
        return service

    def connect(self) -> None:
        client = ControllerClient(self.host, self.port, self.token, name="api")
        client.on_event = self.on_event
        client.on_lost = lambda why: self._on_lost(client, why)
        hello = client.connect()
        self.config = RobotConfig.model_validate(hello["config"])
        self.backend = str(hello["backend"])
        self._client, self.lost = client, None
        self._last_state = dict(client.state)

    def close(self) -> None:
        self._closing = True
        client = self._client
        if client is not None and self.lost is None:
            try:
                client.request("estop", detail="the server is stopping")
            except StalkbotError as exc:
                log.warning("the robot could not be e-stopped at shutdown: %s", exc)
        if client is not None:
            client.close()
        if self.process is not None:
            self.process.stop()

    def _on_lost(self, client: ControllerClient, why: str) -> None:
        if client is not self._client:  # an earlier link, closed on a restart
            return
        if self.process is not None:
            # the link closes a moment before the process is reaped: say how it ended
            ended = self.process.wait(0.5)
            why = f"the controller process ended ({ended})" if ended else why
        self.lost = why
        if self._closing:
            return
        log.error("the robot's controller is lost: %s", why)
        if self.on_event is not None:
            self.on_event(
                {"name": LOST, "from_state": self._last_state.get("state", "?"),
                 "to_state": "fault", "detail": why}
            )  # fmt: skip

    @property
    def simulated(self) -> bool:
        return self.backend == "sim"

    # -- state --------------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The newest state, with the server's own fields; a lost controller is a fault."""
        client = self._client
        lost = self.lost or (None if client is None else client.lost)
        if client is not None and lost is None:
            self._last_state = client.state
            snap = dict(client.state)
        else:
            snap = dict(self._last_state)
            snap.update(
                state="fault",
                fault=LOST,
                fault_detail=f"{lost}; an operator's reset starts the controller again",
                busy=None,
            )
        snap.pop("type", None)
        snap["controller"] = {
            "alive": lost is None,
            "pid": None if self.process is None else self.process.pid,
            "external": self.process is None,
            "lost": lost,
        }
        snap.update(self.extra_state())
        return snap

    def state_json(self) -> str:
        """The newest state as JSON text, encoded once per snapshot for every reader."""
        client = self._client
        alive = client is not None and self.lost is None and client.lost is None
        key = client.state_seq if alive and client is not None else -1
        if key != self._encoded[0] or key == -1:
            self._encoded = (key, json.dumps(self.state()))
        return self._encoded[1]

    @property
    def pose(self) -> F64:
        """T_world_robot from the newest state."""
        s = self.state()
        return planar_pose(
            float(s.get("x_m", 0.0)),
            float(s.get("y_m", 0.0)),
            float(s.get("yaw_rad", 0.0)),
            float(s.get("z_m", 0.0)),
        )

    # -- commands -----------------------------------------------------------------------------

    def _link(self) -> ControllerClient:
        client = self._client
        lost = self.lost or (None if client is None else client.lost)
        if client is None or lost is not None:
            raise StalkbotError(
                f"the robot's controller is not running ({lost}); an operator's reset starts "
                "it again"
            )
        return client

    def estop(self, detail: str = "") -> dict[str, Any]:
        """Latch the e-stop in the controller; its acknowledgement (sent once latched)."""
        return self._link().request("estop", detail=detail)

    async def estop_async(self, detail: str = "") -> dict[str, Any]:
        """:meth:`estop` awaited on an event loop: no thread waits for the acknowledgement."""
        ack = self._link().send("estop", detail=detail)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(ack), ACK_TIMEOUT_S)
        except TimeoutError:
            raise ControllerLost(
                f"the controller did not acknowledge the e-stop within {ACK_TIMEOUT_S:g} s"
            ) from None

    def loop(self) -> dict[str, Any]:
        """The controller loop's histograms of periods and lateness."""
        return dict(self._link().request("loop")["loop"])

    def heartbeat(self) -> None:
        """Pass an operator's heartbeat on, without waiting for its acknowledgement."""
        self._link().send("heartbeat")

    def reset(self) -> dict[str, Any]:
        """Leave an e-stop or a fault; a lost controller is started (or reached) again, in the
        same field at the pose last seen."""
        if self.lost is None:
            return self._link().request("reset")
        with self._restart:
            if self.lost is not None:
                self._restart_controller()
        return {"ok": True, "state": self.state()["state"], "restarted": True}

    def _restart_controller(self) -> None:
        last = dict(self._last_state)
        if self._client is not None:
            self._client.close()
        if self.process is not None:
            self.process.stop()
            self.port = self.process.start()
            self.token = self.process.token
        self.connect()
        log.info("the robot's controller is running again")
        pose = planar_pose(
            float(last.get("x_m", 0.0)),
            float(last.get("y_m", 0.0)),
            float(last.get("yaw_rad", 0.0)),
            float(last.get("z_m", 0.0)),
        )
        if self.field is not None and self.simulated:
            self._link().request("field", timeout_s=10, **self.field.command(pose[0, 3]))
        self._link().request("place", pose=pose.tolist())

    def set_field(self, field_: TwinField, x_m: float | None = None) -> None:
        """Stand the simulated robot in ``field_`` at ``x_m`` along the row (default: where it
        is, kept within the row); refused while a motion runs."""
        if not self.simulated:
            raise StalkbotError("only the simulated robot stands in a twin field")
        self._link().request("field", timeout_s=10, **field_.command(x_m))
        self.field = field_

    def place(self, pose: F64) -> None:
        """Put the robot at ``pose`` (T_world_robot) without moving it."""
        self._link().request("place", pose=np.asarray(pose, dtype=np.float64).tolist())

    def start(self, op: str, **fields: Any) -> Motion:
        """Start a motion (move, sweep, jog, measure); refused at once, with the reason, while
        the robot is stopped or busy or the command is outside its limits."""
        return self._link().start_motion(op, **fields)

    def abandon(self, motion: Motion) -> None:
        """Stop a started motion nobody will wait for (its job could not be stored)."""
        try:
            self._link().send("cancel", motion=motion.id)
        except StalkbotError as exc:
            log.warning("a motion with no job could not be stopped: %s", exc)

    def finish(
        self,
        motion: Motion,
        *,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> dict[str, Any]:
        """Wait for a started motion to end (its progress to ``progress``); its result."""
        motion.progress = progress
        try:
            return self._link().wait_motion(motion, cancel)
        except ControllerLost as exc:
            raise StalkbotError(f"the {motion.op} stopped: {self.lost or exc}") from exc


def parse_robot_url(url: str) -> tuple[str, int]:
    """(host, port) of ``tcp://host:port``."""
    rest = url.removeprefix("tcp://")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536 or url == rest:
        raise StalkbotError(f"robot_url {url!r}: give the controller as tcp://HOST:PORT")
    return host.strip("[]"), int(port)
