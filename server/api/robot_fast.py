"""The robot's e-stop, heartbeat and state answered before FastAPI routes the request.

These are the requests a field robot's consoles send most often and that must be answered
soonest; routing a request through the application's routers and dependencies costs more than
answering it. :class:`RobotFastPath` answers them first when the request's token is one the
server already knows (its users cache, which every authenticated request fills), by calling the
functions the routes call, so the answers are the routes' own. Every other request, and these
with an unknown token or too low a role, go on to the routes, which say what is wrong.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from pipeline.errors import StalkbotError
from server.api.robot_deps import latch_estop
from server.api.robot_models import Ack
from server.services.robot import RobotService
from server.store.models import Role, User
from server.store.users import hash_token

Answer = Callable[[Any, User], Awaitable[bytes | None]]
"""What a fast route answers (JSON bytes), or None to leave the request to the route."""


async def _state(app: Any, user: User) -> bytes:
    robot: RobotService = app.state.robot
    return robot.state_json().encode()


async def _estop(app: Any, user: User) -> bytes:
    return (await latch_estop(app, user)).model_dump_json().encode()


async def _heartbeat(app: Any, user: User) -> bytes | None:
    if Role(user.role).rank < Role.operator.rank:
        return None  # the route's 403 says why
    robot: RobotService = app.state.robot
    try:
        robot.heartbeat()
    except StalkbotError:
        return None  # the route's 409 says why
    return Ack(state=str(robot.state()["state"])).model_dump_json().encode()


ROUTES: dict[tuple[str, str], Answer] = {
    ("GET", "/api/robot/state"): _state,
    ("POST", "/api/robot/estop"): _estop,
    ("POST", "/api/robot/heartbeat"): _heartbeat,
}


class RobotFastPath:
    """ASGI middleware answering :data:`ROUTES` (module docstring)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        answer = ROUTES.get((scope.get("method", ""), scope.get("path", "")))
        user = None if answer is None or scope["type"] != "http" else _known_user(scope)
        if answer is None or user is None:
            await self.app(scope, receive, send)
            return
        body = await answer(scope["app"], user)
        if body is None:
            await self.app(scope, receive, send)
            return
        await _drain(receive)
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def _known_user(scope: dict[str, Any]) -> User | None:
    """The user of the request's bearer token, if the server knows it already."""
    for name, value in scope["headers"]:
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            if scheme.lower() != "bearer" or not token:
                return None
            users: dict[str, User] = scope["app"].state.users
            return users.get(hash_token(token.strip()))
    return None


async def _drain(receive: Any) -> None:
    """Read whatever body came with the request (these routes take none)."""
    more = True
    while more:
        message = await receive()
        more = message.get("type") == "http.request" and bool(message.get("more_body"))
