"""What the robot routes share: the app's robot service, the event log, a motion started
with its refusal as a 409, and the e-stop as the API and its fast path latch it."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import HTTPException, Request, status

from hardware.controller.client import Motion
from pipeline.errors import StalkbotError
from server.api.robot_models import EstopAck
from server.services.robot import RobotService
from server.store.event_log import LoggedEvent
from server.store.models import User

log = logging.getLogger("stalkbot.robot")


def robot_service(request: Request) -> RobotService:
    return request.app.state.robot  # type: ignore[no-any-return]


def log_event(request: Request, name: str, state: str, user: User | None, detail: str = "") -> None:
    """Queue a robot event for the store; never waits on it."""
    user_id = None if user is None else user.id
    request.app.state.events.put(LoggedEvent(name, state, detail, user_id))


def started(robot: RobotService, op: str, **fields: Any) -> Motion:
    """Start a motion; a refusal (stopped, busy, out of limits, no controller) is a 409 with
    the controller's reason."""
    try:
        return robot.start(op, **fields)
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


async def latch_estop(app: Any, user: User) -> EstopAck:
    """E-stop through the controller, awaited without holding a worker thread; the log entry
    is queued after the latch."""
    robot: RobotService = app.state.robot
    who = user.name
    try:
        ack = await robot.estop_async(f"e-stop by {who}")
        latched, state = True, str(ack.get("state", "estopped"))
        at = ack.get("latched_monotonic_s")
    except StalkbotError as exc:  # no controller: nothing is driven, say so
        latched, state, at = False, robot.state()["state"], None
        log.error("e-stop by %s could not reach the controller: %s", who, exc)
    events = app.state.events
    events.put(LoggedEvent("estop", state, f"api: {who}", user.id))
    return EstopAck(state=state, latched=latched, latched_at_s=at, log_pending=events.backlog > 0)
