"""The safety path: the e-stop and the heartbeat answered by a process of their own.

A small HTTP and WebSocket server beside the API (``stalkbot serve`` starts it on
``safety_port``) holding one connection to the robot's controller. Nothing else runs in it, so
an e-stop is latched and answered however busy the API process is, and even while it hangs.

- ``POST /estop`` (any user): the token as ``Authorization: Bearer`` or as the body (plain text:
  a browser then sends it without asking first, CORS's preflight); answered
  ``{"ok", "state", "latched", "latched_at_s"}`` once the controller has latched it.
- ``POST /heartbeat`` (operators): passed on to the controller.
- ``/ws?token=`` (WebSocket): ``{"op": "estop"}`` and ``{"op": "heartbeat"}`` messages, each
  answered ``{"type": "ack", "op", "ok", ...}``.
- ``GET /health``: whether the controller is linked.

Any origin may call it: the token is the credential, and no cookie is involved. Users are read
from the store when it starts and on a token it does not know yet (then kept), so a store that
is down later does not stop a known user's e-stop. The supervisor's own event records every
e-stop ("e-stop by NAME (safety path)"), which the API stores in the event log.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine
from sqlmodel import Session, select
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from hardware.controller.client import ACK_TIMEOUT_S, ControllerClient
from pipeline.errors import StalkbotError
from server.store.models import Role, User
from server.store.users import hash_token

log = logging.getLogger("stalkbot.safety")

RECONNECT_S = 0.2
"""How soon a lost controller link is tried again (the controller may be starting again)."""
CORS = {
    "Access-Control-Allow-Origin": "*",
    "Access-Control-Allow-Headers": "Authorization, Content-Type",
    "Access-Control-Allow-Methods": "POST, GET, OPTIONS",
    "Access-Control-Max-Age": "7200",
}


@dataclass(frozen=True)
class Caller:
    id: int
    name: str
    role: Role


class Users:
    """Token digests to users: all of the store's at the start, and each new one on its first
    request (a user added later)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._known: dict[str, Caller] = {}
        try:
            self._load(None)
        except Exception as exc:  # the store is down at the start: tokens are looked up later
            log.warning("the safety path could not read the users yet: %s", exc)

    def _load(self, digest: str | None) -> Caller | None:
        with Session(self.engine) as session:
            query = select(User)
            if digest is not None:
                query = query.where(User.token_hash == digest)
            for u in session.exec(query).all():
                self._known[u.token_hash] = Caller(int(u.id or 0), u.name, Role(u.role))
        return None if digest is None else self._known.get(digest)

    async def find(self, token: str | None) -> Caller | None:
        if not token:
            return None
        digest = hash_token(token)
        known = self._known.get(digest)
        if known is not None:
            return known
        try:
            return await run_in_threadpool(self._load, digest)
        except Exception as exc:  # the store is down: an unknown token stays unknown
            log.warning("the safety path could not look a token up: %s", exc)
            return None


class Link:
    """The connection to the controller, made again whenever it is lost."""

    def __init__(self, host: str, port: int, token: str | None) -> None:
        self.host, self.port, self.token = host, port, token
        self.client: ControllerClient | None = None
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._keep, name="stalkbot-safety-link", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        if self.client is not None:
            self.client.close()

    @property
    def up(self) -> bool:
        return self.client is not None and self.client.lost is None

    def _keep(self) -> None:
        while not self._closing.is_set():
            if not self.up:
                client = ControllerClient(self.host, self.port, self.token, name="safety")
                try:
                    client.connect(timeout_s=2.0)
                    self.client = client
                    log.info("the safety path is linked to the controller")
                except StalkbotError:
                    client.close()
            self._closing.wait(RECONNECT_S)

    def linked(self) -> ControllerClient:
        client = self.client
        if client is None or client.lost is not None:
            raise StalkbotError("the safety path has no link to the robot's controller")
        return client


async def latch(link: Link, caller: Caller) -> dict[str, Any]:
    """E-stop through the controller; the acknowledgement's fields once it latched."""
    ack = link.linked().send("estop", detail=f"e-stop by {caller.name} (safety path)")
    try:
        done = await asyncio.wait_for(asyncio.wrap_future(ack), ACK_TIMEOUT_S)
    except TimeoutError:
        raise StalkbotError("the controller did not acknowledge the e-stop in time") from None
    return {
        "ok": True,
        "state": done.get("state", "estopped"),
        "latched": True,
        "latched_at_s": done.get("latched_monotonic_s"),
    }


def heartbeat(link: Link, caller: Caller) -> dict[str, Any]:
    """Pass an operator's heartbeat on; a refusal says why."""
    if caller.role.rank < Role.operator.rank:
        raise PermissionError(f"{caller.name} is a {caller.role}; heartbeats need an operator")
    link.linked().send("heartbeat")
    return {"ok": True}


def _token(request: Request, body: bytes) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    text = body.decode("utf-8", "replace").strip()
    return text or None


def _answer(content: dict[str, Any], status: int = 200) -> JSONResponse:
    return JSONResponse(content, status_code=status, headers=CORS)


def build_app(users: Users, link: Link) -> Starlette:
    """The safety path's application (module docstring)."""

    async def caller_of(request: Request) -> tuple[Caller | None, Response | None]:
        if request.method == "OPTIONS":
            return None, Response(status_code=204, headers=CORS)
        caller = await users.find(_token(request, await request.body()))
        if caller is None:
            why = "a known token is needed (Authorization: Bearer TOKEN, or the token as the body)"
            return None, _answer({"detail": why}, 401)
        return caller, None

    async def estop(request: Request) -> Response:
        caller, refused = await caller_of(request)
        if caller is None:
            return refused  # type: ignore[return-value]
        try:
            return _answer(await latch(link, caller))
        except StalkbotError as exc:
            return _answer({"ok": False, "latched": False, "detail": str(exc)}, 503)

    async def beat(request: Request) -> Response:
        caller, refused = await caller_of(request)
        if caller is None:
            return refused  # type: ignore[return-value]
        try:
            return _answer(heartbeat(link, caller))
        except PermissionError as exc:
            return _answer({"detail": str(exc)}, 403)
        except StalkbotError as exc:
            return _answer({"ok": False, "detail": str(exc)}, 503)

    async def health(request: Request) -> Response:
        return _answer({"status": "ok", "linked": link.up})

    async def stream(websocket: WebSocket) -> None:
        caller = await users.find(websocket.query_params.get("token"))
        if caller is None:
            await websocket.close(code=4401, reason="unknown token")
            return
        await websocket.accept()
        try:
            while True:
                text = await websocket.receive_text()
                try:
                    op = json.loads(text).get("op")
                except (ValueError, AttributeError):
                    op = None
                reply: dict[str, Any] = {"type": "ack", "op": op}
                try:
                    if op == "estop":
                        reply.update(await latch(link, caller))
                    elif op == "heartbeat":
                        reply.update(heartbeat(link, caller))
                    else:
                        reply.update(ok=False, error='send {"op": "estop"} or {"op": "heartbeat"}')
                except (StalkbotError, PermissionError) as exc:
                    reply.update(ok=False, error=str(exc))
                await websocket.send_text(json.dumps(reply))
        except WebSocketDisconnect:
            return

    return Starlette(
        routes=[
            Route("/estop", estop, methods=["POST", "OPTIONS"]),
            Route("/heartbeat", beat, methods=["POST", "OPTIONS"]),
            Route("/health", health, methods=["GET"]),
            WebSocketRoute("/ws", stream),
        ]
    )


def wait_linked(link: Link, timeout_s: float) -> bool:
    """Whether the link came up within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not link.up and time.monotonic() < deadline:
        time.sleep(0.02)
    return link.up
