"""A real ``stalkbot serve`` process started from outside, as the benchmarks and the
end-to-end tests use it.

:func:`serve` starts ``stalkbot serve`` on a free port of 127.0.0.1 with a data directory of its
own, in a session of its own, and times it from the process start to the first 200 on
``/api/health``; :func:`add_user` makes a user with a token in its store; :class:`RawHttp` is a
minimal keep-alive client for load generators that must not spend the server's CPU.
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from pipeline.errors import StalkbotError

REPO = Path(__file__).resolve().parents[2]
TOKEN = re.compile(r"\?token=(\S+)")


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Served:
    """A running ``stalkbot serve``: its process, URL, the token its first start printed (None
    when the data directory had users already), and how long it took to answer."""

    process: subprocess.Popen[str]
    url: str
    data: Path
    startup_s: float
    token: str | None
    output: list[str] = field(default_factory=list)

    def headers(self, token: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {token or self.token}"}

    def kill(self) -> None:
        """SIGKILL the server process (its workers are left to notice on their own)."""
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=30)


def stalkbot_command(*args: str) -> list[str]:
    """``stalkbot ARGS`` run by this interpreter from this checkout."""
    return [sys.executable, "-c", "from server.cli import main; main()", *args]


def _env(database_url: str | None, extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {**os.environ, **(extra or {})}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    for key in ("DATABASE_URL", "STALKBOT_DATABASE_URL"):
        env.pop(key, None)
    # no starter twin field: its generation would load the machine while it is measured
    env["STALKBOT_STARTER_FIELD"] = "false"
    env.setdefault("STALKBOT_SAFETY_PORT", "0")  # several servers at once (the tests)
    if database_url is not None:
        env["DATABASE_URL"] = database_url
    return env


def add_user(data: Path, name: str, role: str, database_url: str | None = None) -> str:
    """``stalkbot user add``; the token it printed."""
    out = subprocess.run(
        stalkbot_command("user", "add", name, "--role", role, "--data", str(data)),
        capture_output=True,
        text=True,
        env=_env(database_url),
        cwd=REPO,
        timeout=120,
    )
    if out.returncode != 0:
        raise StalkbotError(f"stalkbot user add failed: {out.stderr.strip()}")
    return out.stdout.strip().rsplit(" ", 1)[-1]


@contextmanager
def serve(
    data: Path,
    *,
    port: int | None = None,
    database_url: str | None = None,
    timeout_s: float = 120.0,
    poll_s: float = 0.005,
    stop: bool = True,
    env: dict[str, str] | None = None,
) -> Iterator[Served]:
    """Start ``stalkbot serve --data DATA`` on ``port`` (a free one), wait for the first 200 on
    ``/api/health``, yield it; stop it afterwards (SIGINT, then SIGKILL) unless it is gone or
    ``stop`` is False. ``env`` adds to its environment. Its stderr (JSON logs) goes to
    ``DATA/serve.log``."""
    data.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    url = f"http://127.0.0.1:{port}"
    log = (data / "serve.log").open("ab")
    t0 = time.perf_counter()
    process = subprocess.Popen(
        stalkbot_command("serve", "--port", str(port), "--data", str(data)),
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=_env(database_url, env),
        cwd=REPO,
        start_new_session=True,
    )
    log.close()
    output: list[str] = []

    def read() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            output.append(line)

    reader = threading.Thread(target=read, name="serve-stdout", daemon=True)
    reader.start()
    startup = None
    try:
        with httpx.Client(timeout=1.0) as http:
            while startup is None:
                if process.poll() is not None:
                    tail = (data / "serve.log").read_text(errors="replace")[-2000:]
                    raise StalkbotError(f"stalkbot serve exited ({process.returncode}): {tail}")
                if time.perf_counter() - t0 > timeout_s:
                    raise StalkbotError(f"stalkbot serve did not answer within {timeout_s} s")
                try:
                    if http.get(f"{url}/api/health").status_code == 200:
                        startup = time.perf_counter() - t0
                        break
                except httpx.TransportError:
                    pass
                time.sleep(poll_s)
        # the first start prints the token before it serves; the reader may lag a little
        deadline = time.monotonic() + 0.5
        while not any(TOKEN.search(line) for line in output) and time.monotonic() < deadline:
            time.sleep(0.01)
        found = next((m.group(1) for line in output if (m := TOKEN.search(line))), None)
        yield Served(process, url, data, startup, found, output)
    finally:
        if stop and process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(timeout=10)
        reader.join(timeout=5)


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0-1) of ``values``, nearest rank."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * len(ordered)) - 1))]


class RawHttp:
    """A minimal HTTP/1.1 keep-alive client on one asyncio connection: a request's bytes out,
    the status and body back (responses with a Content-Length only, as the server's are). The
    load clients share the machine with the server; httpx spends about a millisecond of CPU per
    request, which a bench of 50 clients would otherwise measure as the server's latency."""

    def __init__(self, url: str, token: str) -> None:
        host_port = url.removeprefix("http://").rstrip("/")
        self.host, _, port = host_port.partition(":")
        self.port = int(port or 80)
        self.auth = f"Authorization: Bearer {token}\r\n"
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> RawHttp:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.writer is not None:
            self.writer.close()

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
        assert self.reader is not None and self.writer is not None
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\n{self.auth}"
        if body:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode() + b"\r\n" + body)
        header = await self.reader.readuntil(b"\r\n\r\n")
        lines = header.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        length = 0
        for line in lines[1:]:
            name, _, value = line.partition(":")
            if name.strip().lower() == "content-length":
                length = int(value)
        return status, await self.reader.readexactly(length)
