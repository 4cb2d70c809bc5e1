"""The controller as a process: ``stalkbot robot run`` and the child ``stalkbot serve`` starts.

:func:`run_controller` builds the robot (the simulation in real time; the HEBI robot once it
has every driver), starts the control loop and the listener, says where it listens, then waits
for SIGTERM or SIGINT. Started by a server (``parent_pid``), it also stops when that server's
process is gone: the link closing has stopped any motion already, and a controller whose server
died has no one to answer; alone, it keeps serving whoever connects next.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import threading
from types import FrameType

from pydantic import BaseModel, Field

from hardware.clock import RealClock, set_realtime_priority
from hardware.config import RobotConfig
from hardware.controller.core import Controller
from hardware.controller.process import check_backend
from hardware.controller.server import ControllerServer
from hardware.robot import Robot
from pipeline.errors import StalkbotError

log = logging.getLogger("stalkbot.controller")

SWITCH_INTERVAL_S = 0.0005
"""How long one thread of the process may hold the interpreter before another may run: the
connection thread's work cannot hold the loop back longer than this (Python's default is 5 ms,
more than the loop's period)."""
PARENT_POLL_S = 0.1
CONNECTIONS_PRIORITY = 40
"""SCHED_FIFO priority of the controller's other threads (the loop's is
:data:`hardware.controller.core.REALTIME_PRIORITY`)."""


class ControllerAddress(BaseModel):
    """Where a controller run on its own listens (``stalkbot robot run``)."""

    host: str = "127.0.0.1"
    port: int = Field(8100, ge=1, le=65535)


def build_controller(robot: str = "sim", config: RobotConfig | None = None) -> Controller:
    """The controller of the ``robot`` backend, not yet started."""
    check_backend(robot)
    from hardware.sim.backend import SimRobot

    cfg = config or RobotConfig()
    clock = RealClock(spin_s=0.0)
    sim = SimRobot(cfg, clock, [], seed=0)
    return Controller(Robot(sim, cfg, clock, auto_heartbeat=False), sim=sim, backend=robot)


def run_controller(
    host: str,
    port: int,
    token: str | None,
    *,
    robot: str = "sim",
    ready_fd: int | None = None,
    parent_pid: int | None = None,
) -> None:
    """Run the controller until SIGTERM/SIGINT (or, with ``parent_pid``, until that process
    ends). Writes the port it listens on to ``ready_fd`` (then closes it) and says so on
    stderr."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # Every thread of the process runs at real-time priority (threads inherit it from this
    # one), the control loop's a step above: a thread holding the interpreter that an
    # ordinary process could preempt would make the loop wait on that process.
    realtime = set_realtime_priority(CONNECTIONS_PRIORITY)
    controller = build_controller(robot)
    # what the start-up made lives as long as the process: collections need not walk it
    gc.collect()
    gc.freeze()
    try:
        server = ControllerServer(controller, host, port, token)
    except OSError as exc:
        raise StalkbotError(f"the controller cannot listen on {host}:{port}: {exc}") from exc
    stop = threading.Event()
    why = ["stopped"]

    def on_signal(signum: int, frame: FrameType | None) -> None:
        why[0] = f"signal {signal.Signals(signum).name}"
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    controller.start()
    server.start()
    if parent_pid is not None:
        threading.Thread(
            target=_watch_parent, args=(parent_pid, stop, why), name="stalkbot-parent", daemon=True
        ).start()
    where = f"{server.host}:{server.port}"
    print(f"stalkbot controller ({robot}) listening on {where}", file=sys.stderr, flush=True)
    if not realtime:
        log.warning("the controller runs at normal priority: a busy machine can delay it")
    if ready_fd is not None:
        os.write(ready_fd, f"{server.port}\n".encode())
        os.close(ready_fd)
    stop.wait()
    log.info("the controller stops: %s", why[0])
    controller.close(f"the controller stops: {why[0]}")
    server.close()


def _watch_parent(parent_pid: int, stop: threading.Event, why: list[str]) -> None:
    while not stop.wait(PARENT_POLL_S):
        if os.getppid() != parent_pid:
            why[0] = "the server process that started it is gone"
            stop.set()
