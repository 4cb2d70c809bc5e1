"""A client of the controller: commands with acknowledgements, motions, the state stream.

:class:`ControllerClient` keeps one connection. A reader thread takes every message: the
newest ``state`` is kept (:attr:`ControllerClient.state`), ``event`` messages go to
``on_event``, acknowledgements and a motion's ``progress`` and ``done`` settle what waits for
them. When the link closes every waiter fails with :class:`ControllerLost`, and ``on_lost`` is
told why. Sending never waits on another sender for longer than one write.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any

from hardware.controller.protocol import PROTOCOL_VERSION, LineBuffer, encode
from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken, ProgressCallback

log = logging.getLogger("stalkbot.robot")

ACK_TIMEOUT_S = 2.0
"""A command not acknowledged in this long means the controller is not answering."""


class ControllerLost(StalkbotError):
    """The link to the controller is gone (it stopped, or its process ended)."""


class Refused(StalkbotError):
    """The controller refused a command; the message says why."""


@dataclass
class Motion:
    """A motion the controller accepted: its command id, and what settles when it ends."""

    id: int
    op: str
    done: Future[dict[str, Any]] = field(default_factory=Future)
    progress: ProgressCallback | None = None


class ControllerClient:
    """One connection to a controller at ``host``:``port`` (module docstring)."""

    def __init__(
        self,
        host: str,
        port: int,
        token: str | None,
        *,
        name: str = "api",
        on_event: Callable[[dict[str, Any]], None] | None = None,
        on_lost: Callable[[str], None] | None = None,
    ) -> None:
        self.host, self.port, self.token, self.name = host, port, token, name
        self.on_event = on_event
        self.on_lost = on_lost
        self.state: dict[str, Any] = {}
        self.state_seq = 0
        """Counts the state messages received (a new number: a new snapshot)."""
        self.state_at_s = 0.0
        self.hello: dict[str, Any] = {}
        self.lost: str | None = None
        self._ids = itertools.count(1)
        self._acks: dict[int, Future[dict[str, Any]]] = {}
        self._motions: dict[int, Motion] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._closing = False
        self._reader: threading.Thread | None = None

    # -- the link -----------------------------------------------------------------------------

    def connect(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """Connect and say hello; the controller's hello (its pid, backend, config, state)."""
        try:
            sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except OSError as exc:
            raise ControllerLost(
                f"cannot reach the controller at {self.host}:{self.port}: {exc}"
            ) from exc
        sock.settimeout(None)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._reader = threading.Thread(target=self._read, name="stalkbot-link", daemon=True)
        self._reader.start()
        self.hello = self.request(
            "hello", timeout_s, version=PROTOCOL_VERSION, token=self.token, name=self.name
        )
        return self.hello

    def close(self) -> None:
        self._closing = True
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=2)

    # -- commands -----------------------------------------------------------------------------

    def send(self, op: str, **fields: Any) -> Future[dict[str, Any]]:
        """Send a command; its acknowledgement's future (a refusal raises :class:`Refused`)."""
        ident = next(self._ids)
        ack: Future[dict[str, Any]] = Future()
        with self._lock:
            if self.lost is not None:
                ack.set_exception(ControllerLost(self.lost))
                return ack
            self._acks[ident] = ack
        self._write({"op": op, "id": ident, **fields})
        return ack

    def request(self, op: str, timeout_s: float = ACK_TIMEOUT_S, **fields: Any) -> dict[str, Any]:
        """Send a command and wait for its acknowledgement."""
        try:
            return self.send(op, **fields).result(timeout=timeout_s)
        except FutureTimeout:
            raise ControllerLost(
                f"the controller did not acknowledge {op!r} within {timeout_s:g} s"
            ) from None

    def start_motion(
        self, op: str, progress: ProgressCallback | None = None, **fields: Any
    ) -> Motion:
        """Send a motion command; the accepted motion (a refusal raises :class:`Refused` at
        once, with the reason)."""
        ident = next(self._ids)
        motion = Motion(ident, op, progress=progress)
        ack: Future[dict[str, Any]] = Future()
        with self._lock:
            if self.lost is not None:
                raise ControllerLost(self.lost)
            self._acks[ident] = ack
            self._motions[ident] = motion
        self._write({"op": op, "id": ident, **fields})
        try:
            ack.result(timeout=ACK_TIMEOUT_S)
        except FutureTimeout:
            raise ControllerLost(
                f"the controller did not acknowledge {op!r} within {ACK_TIMEOUT_S:g} s"
            ) from None
        except BaseException:
            with self._lock:
                self._motions.pop(ident, None)
            raise
        return motion

    def wait_motion(
        self, motion: Motion, cancel: CancelToken | None = None, timeout_s: float = 600.0
    ) -> dict[str, Any]:
        """Wait for ``motion`` to end; its result. A cancel is passed on to the controller;
        a motion that stopped raises :class:`StalkbotError` (:class:`Cancelled` if cancelled)."""
        deadline = time.monotonic() + timeout_s
        asked = False
        while True:
            try:
                done = motion.done.result(timeout=0.05)
                break
            except FutureTimeout:
                if cancel is not None and cancel.cancelled and not asked:
                    asked = True
                    self.send("cancel", motion=motion.id)
                if time.monotonic() > deadline:
                    self.send("estop", detail=f"{motion.op} ran past {timeout_s:g} s")
                    why = f"{motion.op} ran past {timeout_s:g} s: e-stopped"
                    raise StalkbotError(why) from None
        if done.get("ok"):
            return dict(done.get("result") or {})
        error = str(done.get("error") or "the motion stopped")
        if done.get("kind") == "cancelled":
            raise Cancelled(error)
        raise StalkbotError(error)

    # -- the reader ---------------------------------------------------------------------------

    def _write(self, message: dict[str, Any]) -> None:
        data = encode(message)
        sock = self._sock
        try:
            if sock is None:
                raise OSError("not connected")
            with self._send_lock:
                sock.sendall(data)
        except OSError as exc:
            self._lose(f"the link to the controller failed: {exc}")

    def _read(self) -> None:
        inbox = LineBuffer()
        sock = self._sock
        why = "the controller closed the link"
        while sock is not None:
            try:
                data = sock.recv(1 << 16)
            except OSError as exc:
                why = f"the link to the controller failed: {exc}"
                break
            if not data:
                break
            try:
                for line in inbox.feed(data):
                    self._dispatch(json.loads(line))
            except ValueError as exc:
                why = f"the controller sent a malformed message: {exc}"
                break
        self._lose(why)

    def _dispatch(self, message: dict[str, Any]) -> None:
        kind = message.get("type")
        # an ack's or a motion's end's snapshot, kept before any waiter wakes
        if isinstance(message.get("snapshot"), dict):
            self._adopt(message["snapshot"])
        if kind == "state":
            self._adopt(message)
        elif kind == "event":
            if self.on_event is not None:
                self.on_event(message)
        elif kind == "ack":
            with self._lock:
                ack = self._acks.pop(message.get("id") or -1, None)
                if not message.get("ok"):
                    self._motions.pop(message.get("id") or -1, None)
            if ack is not None:
                if message.get("ok"):
                    ack.set_result(message)
                else:
                    ack.set_exception(Refused(str(message.get("error") or "refused")))
        elif kind == "progress":
            motion = self._motions.get(message.get("id") or -1)
            if motion is not None and motion.progress is not None:
                motion.progress(float(message.get("fraction", 0.0)), str(message.get("message")))
        elif kind == "done":
            with self._lock:
                motion = self._motions.pop(message.get("id") or -1, None)
            if motion is not None:
                motion.done.set_result(message)

    def _adopt(self, state: dict[str, Any]) -> None:
        """Keep ``state`` if it is newer than the one kept (an acknowledgement's snapshot can
        overtake a state message the loop made just before the command)."""
        newer = float(state.get("t_monotonic_s", 0.0))
        if newer >= float(self.state.get("t_monotonic_s", 0.0)):
            self.state, self.state_at_s = state, time.monotonic()
            self.state_seq += 1

    def _lose(self, why: str) -> None:
        with self._lock:
            if self.lost is not None:
                return
            self.lost = why
            acks, self._acks = self._acks, {}
            motions, self._motions = self._motions, {}
        if not self._closing:
            log.warning("the controller link is lost: %s", why)
        # told first, so that whoever a waiter wakes reads the loss as its owner explains it
        if self.on_lost is not None:
            self.on_lost(why)
        for ack in acks.values():
            if not ack.done():
                ack.set_exception(ControllerLost(why))
        for motion in motions.values():
            if not motion.done.done():
                motion.done.set_exception(ControllerLost(why))
