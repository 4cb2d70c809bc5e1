"""The controller's connections: a TCP listener and one thread that serves every client.

The thread reads commands and answers them at once (:mod:`hardware.controller.protocol`); an
e-stop is latched before its acknowledgement is written. What the control loop publishes
(state snapshots, supervisor events, a motion's progress and end) reaches this thread through
a queue and a wake-up socket, so the loop never waits on a client. A client that reads slowly
gets the newest state only when it has caught up, and one that falls megabytes behind is
disconnected; commands are never dropped.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import os
import queue
import selectors
import socket
import threading
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from hardware.controller.core import Controller
from hardware.controller.field import FieldGeometry
from hardware.controller.protocol import (
    COMMAND,
    MOTIONS,
    PROTOCOL_VERSION,
    Cancel,
    Estop,
    Heartbeat,
    Hello,
    LineBuffer,
    Loop,
    Place,
    Reset,
    SetField,
    command_error,
    encode,
)
from pipeline.errors import StalkbotError

log = logging.getLogger("stalkbot.controller")

STATE_BACKLOG_BYTES = 64 * 1024
"""A client with more than this still unsent gets no new state until it catches up."""
MAX_BACKLOG_BYTES = 16 * 1024 * 1024
"""A client this far behind is disconnected."""


@dataclass(eq=False)
class Session:
    """One client connection."""

    sock: socket.socket
    peer: str
    name: str = "?"
    greeted: bool = False
    inbox: LineBuffer = field(default_factory=LineBuffer)
    out: bytearray = field(default_factory=bytearray)
    closed: bool = False


class ControllerServer:
    """Serves ``controller`` on ``host``:``port`` (0: any free port, read back as
    :attr:`port`); clients must present ``token`` in their hello when one is set."""

    def __init__(self, controller: Controller, host: str, port: int, token: str | None) -> None:
        self.controller = controller
        self.token = token
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._outbox: queue.SimpleQueue[tuple[Session | None, dict[str, Any]]] = queue.SimpleQueue()
        self._sessions: set[Session] = set()
        self._closing = threading.Event()
        self.on_disconnect: Any = None
        """Called with the number of greeted clients left after one disconnects."""
        controller.broadcast = lambda message: self._post(None, message)
        self._thread = threading.Thread(target=self._serve, name="stalkbot-links", daemon=True)

    def start(self) -> None:
        self._sel.register(self._listener, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        self._wake()
        self._thread.join(timeout=5)

    @property
    def clients(self) -> int:
        return sum(1 for s in self._sessions if s.greeted and not s.closed)

    # -- from any thread ----------------------------------------------------------------------

    def _post(self, session: Session | None, message: dict[str, Any]) -> None:
        self._outbox.put((session, message))
        self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            self._wake_w.send(b"\0")

    # -- the connections' thread --------------------------------------------------------------

    def _serve(self) -> None:
        while not self._closing.is_set():
            for key, mask in self._sel.select(timeout=0.5):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    with contextlib.suppress(BlockingIOError):
                        while self._wake_r.recv(4096):
                            pass
                else:
                    session: Session = key.data
                    if mask & selectors.EVENT_READ:
                        self._read(session)
                    if mask & selectors.EVENT_WRITE and not session.closed:
                        self._flush(session)
            self._deliver()
        for session in list(self._sessions):
            self._drop(session, "the controller is stopping")
        self._sel.close()
        self._listener.close()

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = Session(sock, f"{addr[0]}:{addr[1]}")
        self._sessions.add(session)
        self._sel.register(sock, selectors.EVENT_READ, session)

    def _read(self, session: Session) -> None:
        try:
            data = session.sock.recv(1 << 16)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(session, f"read failed: {exc}")
            return
        if not data:
            self._drop(session, "closed by the client")
            return
        try:
            lines = session.inbox.feed(data)
        except ValueError as exc:
            self._drop(session, str(exc))
            return
        for line in lines:
            self._handle(session, line)
            if session.closed:
                return

    def _deliver(self) -> None:
        """Hand what the loop published to the clients; the newest state once, to those
        that have caught up."""
        state: dict[str, Any] | None = None
        while True:
            try:
                target, message = self._outbox.get_nowait()
            except queue.Empty:
                break
            if message.get("type") == "state":
                state = message
                continue
            if callable(message.get("result")):  # a motion's result, made JSON here
                message["result"] = message["result"]()
            if message.get("type") == "done":  # the robot as the motion left it, as an ack
                message.setdefault("snapshot", self.controller.snapshot())
            data = encode(message)
            for session in [target] if target is not None else list(self._sessions):
                if session.greeted and not session.closed:
                    self._queue(session, data)
        if state is not None:
            data = encode(state)
            for session in list(self._sessions):
                caught_up = len(session.out) < STATE_BACKLOG_BYTES
                if session.greeted and not session.closed and caught_up:
                    self._queue(session, data)

    def _queue(self, session: Session, data: bytes) -> None:
        session.out += data
        if len(session.out) > MAX_BACKLOG_BYTES:
            self._drop(session, "the client fell too far behind")
            return
        self._flush(session)

    def _flush(self, session: Session) -> None:
        try:
            sent = session.sock.send(session.out)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._drop(session, f"write failed: {exc}")
            return
        del session.out[:sent]
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if session.out else 0)
        self._sel.modify(session.sock, want, session)

    def _drop(self, session: Session, why: str) -> None:
        if session.closed:
            return
        session.closed = True
        self._sessions.discard(session)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(session.sock)
        session.sock.close()
        if session.greeted:
            log.info("client %s (%s) disconnected: %s", session.name, session.peer, why)
            self.controller.link_closed(session)
            if self.on_disconnect is not None:
                self.on_disconnect(self.clients)

    # -- commands -----------------------------------------------------------------------------

    def _reply(self, session: Session, message: dict[str, Any]) -> None:
        self._queue(session, encode(message))

    def _handle(self, session: Session, line: bytes) -> None:
        ident: Any = None
        try:
            raw = json.loads(line)
            ident = raw.get("id") if isinstance(raw, dict) else None
            command = COMMAND.validate_python(raw)
        except (ValueError, ValidationError) as exc:
            self._refuse(session, ident, f"a malformed command: {command_error(exc)}")
            return
        if not session.greeted and not isinstance(command, Hello):
            self._refuse(session, command.id, "say hello first (with the protocol version)")
            self._drop(session, "a command before hello")
            return
        try:
            extra = self._dispatch(session, command)
        except StalkbotError as exc:
            self._refuse(session, command.id, str(exc))
            return
        if not session.closed:
            if not isinstance(command, Heartbeat):  # the robot as the command left it
                extra.setdefault("snapshot", self.controller.snapshot())
            self._reply(session, {"type": "ack", "id": command.id, "ok": True, **extra})

    def _refuse(self, session: Session, ident: Any, error: str) -> None:
        ident = ident if isinstance(ident, int) else None
        self._reply(session, {"type": "ack", "id": ident, "ok": False, "error": error})

    def _dispatch(self, session: Session, command: Any) -> dict[str, Any]:
        """Run one command; what its acknowledgement carries besides ``ok``."""
        c = self.controller
        if isinstance(command, Estop):
            latched = c.estop(command.detail or f"e-stop from {session.name}")
            return {"state": c.supervisor.state.value, "latched_monotonic_s": latched}
        if isinstance(command, Heartbeat):
            c.heartbeat()
            return {}
        if isinstance(command, Hello):
            return self._hello(session, command)
        if isinstance(command, Reset):
            c.reset()
            return {"state": c.supervisor.state.value}
        if isinstance(command, Loop):
            return {"loop": c.robot.loop.histograms()}
        if isinstance(command, Cancel):
            return {"cancelled": c.cancel(command.motion, session)}
        if command.op in MOTIONS:
            c.submit(command, session, lambda message: self._post(session, message))
            return {"busy": c.busy}
        if isinstance(command, SetField):
            c.set_field(FieldGeometry.from_command(command), command.x_m)
            return {}
        if isinstance(command, Place):
            if c.busy is not None:
                raise StalkbotError(f"the robot is busy ({c.busy}); it cannot be placed")
            c.place(command.pose)
            return {}
        raise StalkbotError(f"unknown command {command.op!r}")

    def _hello(self, session: Session, hello: Hello) -> dict[str, Any]:
        if hello.version != PROTOCOL_VERSION:
            self._refuse(
                session,
                hello.id,
                f"protocol version {hello.version}; this controller speaks {PROTOCOL_VERSION}",
            )
            self._drop(session, "wrong protocol version")
            return {}
        given = (hello.token or "").encode()
        if self.token is not None and not hmac.compare_digest(given, self.token.encode()):
            self._refuse(session, hello.id, "wrong or missing token (STALKBOT_ROBOT_TOKEN)")
            self._drop(session, "wrong token")
            return {}
        session.name, session.greeted = hello.name, True
        log.info("client %s connected from %s", session.name, session.peer)
        c = self.controller
        return {
            "pid": os.getpid(),
            "backend": c.backend,
            "config": c.config.model_dump(mode="json"),
        }
