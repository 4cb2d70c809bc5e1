"""A server's helper processes: started, watched, stopped.

:class:`ChildProcess` runs a Python module as a child with a token in its environment, learns
the port it listens on through a pipe (``--ready-fd``), and tells how it ended
(``exit_reason``: "signal 9", "exit code 1"), so the server can say why a part of it is gone.
:class:`ControllerProcess` is the robot's controller (``python -m hardware.controller``). A
process started again keeps its port and token, so whoever was connected to it can reconnect.
"""

from __future__ import annotations

import os
import secrets
import select
import subprocess
import sys
import time

from pipeline.errors import StalkbotError

START_TIMEOUT_S = 30.0
BACKENDS = ("sim",)
"""The robots a controller can drive."""


def check_backend(robot: str) -> None:
    """Raise :class:`StalkbotError` saying why the ``robot`` backend cannot run."""
    if robot == "hebi":
        raise StalkbotError(
            "--robot hebi: the HEBI backend drives the arm's two X5 modules, but the linear "
            "stage, the gripper's plunger and the v-block have no drivers in stalkbot yet "
            "(hardware/interfaces.py), so a whole robot cannot run on hardware; use --robot sim"
        )
    if robot not in BACKENDS:
        raise StalkbotError(f"unknown robot backend {robot!r}: choose one of {', '.join(BACKENDS)}")


class ChildProcess:
    """``python -m MODULE ARGS --host HOST --port PORT --ready-fd N --parent-pid P`` with
    ``token_env`` (if any) set to a fresh token and ``env`` added to its environment (module
    docstring). ``what`` names it in errors."""

    def __init__(
        self,
        module: str,
        args: list[str],
        *,
        what: str,
        token_env: str | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        env: dict[str, str] | None = None,
    ) -> None:
        self.module, self.args, self.what = module, args, what
        self.token_env, self.host, self.port = token_env, host, port
        self.env = env or {}
        self.token = secrets.token_urlsafe(24)
        self._proc: subprocess.Popen[bytes] | None = None
        self._ready_fd: int | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def start(self, timeout_s: float = START_TIMEOUT_S) -> int:
        """Start the process; returns the port it listens on once it does."""
        self.launch()
        return self.ready(timeout_s)

    def launch(self) -> None:
        """Start the process without waiting for it (:meth:`ready` waits): its start-up then
        overlaps the caller's."""
        read_fd, write_fd = os.pipe()
        cmd = [
            sys.executable,
            "-m",
            self.module,
            *self.args,
            "--host",
            self.host,
            "--port",
            str(self.port),
            "--ready-fd",
            str(write_fd),
            "--parent-pid",
            str(os.getpid()),
        ]
        env = {**os.environ, **self.env}
        if self.token_env is not None:
            env[self.token_env] = self.token
        try:
            self._proc = subprocess.Popen(cmd, pass_fds=(write_fd,), env=env)
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        self._ready_fd = read_fd

    def ready(self, timeout_s: float = START_TIMEOUT_S) -> int:
        """Wait for the launched process to listen; its port (kept for a start again)."""
        read_fd, self._ready_fd = self._ready_fd, None
        if read_fd is None:
            return self.port
        try:
            line = _read_line(read_fd, timeout_s)
        finally:
            os.close(read_fd)
        if not line.strip().isdigit():
            time.sleep(0.2)
            why = self.exit_reason() or f"no port within {timeout_s:g} s"
            self.stop()
            raise StalkbotError(f"the {self.what} did not start ({why}); see its log above")
        self.port = int(line)
        return self.port

    def exit_reason(self) -> str | None:
        """How the process ended ("signal 9", "exit code 1"), or None while it runs."""
        if self._proc is None:
            return "not started"
        code = self._proc.poll()
        if code is None:
            return None
        return f"signal {-code}" if code < 0 else f"exit code {code}"

    def wait(self, timeout_s: float) -> str | None:
        """Wait up to ``timeout_s`` for the process to end; its exit reason (None: still runs)."""
        if self._proc is not None:
            try:
                self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                return None
        return self.exit_reason()

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM (the process stops in order), then SIGKILL if it hangs."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


class ControllerProcess(ChildProcess):
    """The robot's controller of the ``robot`` backend, listening on ``host``."""

    def __init__(self, robot: str = "sim", host: str = "127.0.0.1") -> None:
        super().__init__(
            "hardware.controller",
            ["--robot", robot],
            what="robot's controller",
            token_env="STALKBOT_ROBOT_TOKEN",
            host=host,
        )
        self.robot = robot

    def launch(self) -> None:
        """As :meth:`ChildProcess.launch`; a backend that cannot run is refused here."""
        check_backend(self.robot)
        super().launch()


def _read_line(fd: int, timeout_s: float) -> str:
    """What is written to ``fd`` up to a newline, EOF or the timeout."""
    deadline = time.monotonic() + timeout_s
    data = b""
    while b"\n" not in data:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            break
        chunk = os.read(fd, 64)
        if not chunk:
            break
        data += chunk
    return data.decode(errors="replace")
