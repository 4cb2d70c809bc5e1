"""The robot's event log in the store, kept off the safety path.

A supervisor event (an e-stop, a fault, a reset) or an operator's robot command is handed to
:meth:`EventLog.put`, which only queues it: the e-stop, the heartbeat and the state stream never
wait on the database. One thread stores what waits, in one transaction; a transaction the
database refuses (it is down, the disk is full, the file is read-only) is tried again after a
pause that doubles up to :data:`MAX_RETRY_S`, and the events stay queued meanwhile.
:attr:`EventLog.backlog` and :attr:`EventLog.error` say how far behind the log is and why, for
the robot's state and the console's banner.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass

from sqlalchemy import Engine
from sqlmodel import Session

from server.store.models import RobotEvent, utcnow

log = logging.getLogger("stalkbot.store")

FIRST_RETRY_S = 0.5
MAX_RETRY_S = 10.0
MAX_BACKLOG = 100_000
"""Events kept while the store refuses them; past this the oldest are dropped (and counted)."""


@dataclass(frozen=True)
class LoggedEvent:
    name: str
    state: str
    detail: str = ""
    user_id: int | None = None


class EventLog:
    """The queue and its writer thread (module docstring)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._pending: deque[tuple[LoggedEvent, object]] = deque()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self.error: str | None = None
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="stalkbot-events", daemon=True)

    @property
    def backlog(self) -> int:
        """Events waiting to be stored."""
        return len(self._pending)

    def start(self) -> None:
        self._thread.start()

    def put(self, event: LoggedEvent) -> None:
        """Queue ``event`` (stamped now); never blocks, never raises."""
        with self._lock:
            self._pending.append((event, utcnow()))
            while len(self._pending) > MAX_BACKLOG:
                self._pending.popleft()
                self.dropped += 1
        self._wake.set()

    def close(self, timeout_s: float = 5.0) -> None:
        """Store what waits (one more try), then stop."""
        self._closing = True
        self._wake.set()
        self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        retry_s = FIRST_RETRY_S
        while True:
            self._wake.wait()
            self._wake.clear()
            while self._pending:
                with self._lock:
                    batch = list(self._pending)
                try:
                    self._store(batch)
                except Exception as exc:  # the store is down: keep them, try again later
                    reason = str(getattr(exc, "orig", None) or exc).splitlines()[0]
                    if self.error is None:
                        log.warning("robot events wait: the store refused them: %s", reason)
                    self.error = f"{type(exc).__name__}: {reason}"
                    if self._closing:
                        return
                    self._wake.wait(retry_s)
                    retry_s = min(2 * retry_s, MAX_RETRY_S)
                    continue
                with self._lock:
                    for _ in range(min(len(batch), len(self._pending))):
                        self._pending.popleft()
                if self.error is not None:
                    log.info("robot events stored again after: %s", self.error)
                self.error, retry_s = None, FIRST_RETRY_S
            if self._closing:
                return

    def _store(self, batch: list[tuple[LoggedEvent, object]]) -> None:
        with Session(self.engine) as session:
            for e, at in batch:
                session.add(
                    RobotEvent(
                        time=at,
                        name=e.name[:64],
                        state=e.state[:32],
                        detail=e.detail,
                        user_id=e.user_id,
                    )
                )
            session.commit()
