"""Where a batch's tasks run: a local process pool, or Ray (local or a cluster), behind one
small interface.

An engine takes a picklable function and a list of argument tuples and yields each call's
:class:`Outcome` as it ends, in any order, at most ``workers`` calls at a time::

    with open_engine(EngineParams(engine="ray", workers=2)) as engine:
        for out in engine.map_unordered(fn, [(a,), (b,)]):
            print(out.index, out.value if out.ok else out.error)

``ships_files`` says whether the engine's workers may not see the caller's disk (Ray: a
cluster's nodes have disks of their own), so a task must carry its input as bytes
(:mod:`server.services.batch.task` does). A failure of one call (a :class:`StalkbotError`, a bug, a
worker that died) is that call's outcome, never the whole map's.

Each worker is one core: its numeric libraries run one thread (Ray does this for tasks of one
CPU; the local pool's initializer does it before NumPy is imported; Open3D's own pool is set
by the batch task), so N workers on N cores do not fight over them. A Ray that is started
here is local (127.0.0.1, no dashboard, no usage report, nothing downloaded) and shut down
when the engine closes; a Ray already started in the process (a caller's, or a test's) is
used and left running.

The tuning (``server/tuning``) can run its trials on the same engines.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, Field

from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken

ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
HTTP2_EMPTY_SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


class EngineParams(BaseModel):
    """Which engine, how many workers, and for Ray where and how long to wait for it."""

    engine: Literal["local", "ray"] = "local"
    workers: int = Field(default=2, ge=1, le=64, description="calls at a time")
    address: str | None = Field(
        default=None, max_length=200, description="Ray cluster (host:port, ray://host:port)"
    )
    connect_timeout_s: float = Field(
        default=20.0, gt=0.0, le=30.0, description="give up on a Ray address after this"
    )
    object_store_mb: int = Field(
        default=256, ge=80, le=65536, description="a local Ray's object store (MiB)"
    )


@dataclass
class Outcome:
    """The end of call ``index``: its value, or the one-line reason it failed."""

    index: int
    value: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def error_text(exc: BaseException) -> str:
    """A failure as one line: a user's error as its message, anything else with its type."""
    if isinstance(exc, StalkbotError):
        return str(exc)
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


class BatchEngine(ABC):
    """Runs calls on ``workers`` workers (see the module docstring)."""

    name: str = ""
    ships_files: bool = False

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.in_flight = workers
        """Calls submitted at a time: more than ``workers`` where the engine itself runs at
        most ``workers`` at once, so the next call's input is ready when a worker frees."""

    @abstractmethod
    def _submit(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> Any: ...

    @abstractmethod
    def _wait(self, pending: list[Any]) -> tuple[list[Any], list[Any]]:
        """Block until one of ``pending`` ended (or a short while passed); (ended, still)."""

    @abstractmethod
    def _result(self, handle: Any) -> Any:
        """The handle's value, or its exception raised."""

    @abstractmethod
    def close(self) -> None: ...

    def map_unordered(
        self,
        fn: Callable[..., Any],
        items: Sequence[tuple[Any, ...]],
        cancel: CancelToken | None = None,
        prepare: Callable[[int, tuple[Any, ...]], tuple[Any, ...]] | None = None,
    ) -> Iterator[Outcome]:
        """``fn(*items[i])`` for each ``i``, yielded as they end. ``prepare`` maps an item to
        its arguments just before it is submitted (e.g. reads a dataset's files into bytes), so
        only the calls in flight hold their payload in memory. Once ``cancel`` is set nothing
        more starts and what has not started is dropped; what runs is let finish (its work is
        worth keeping)."""
        queue = list(enumerate(items))[::-1]
        pending: dict[Any, int] = {}
        while queue or pending:
            while queue and len(pending) < self.in_flight and not (cancel and cancel.cancelled):
                i, args = queue.pop()
                try:
                    args = prepare(i, args) if prepare is not None else args
                except Exception as exc:  # preparing one item fails only that item
                    yield Outcome(i, error=error_text(exc))
                    continue
                pending[self._submit(fn, args)] = i
            if cancel is not None and cancel.cancelled:
                queue.clear()
            if not pending:
                continue
            ended, _ = self._wait(list(pending))
            for handle in ended:
                i = pending.pop(handle)
                try:
                    yield Outcome(i, value=self._result(handle))
                except Exception as exc:
                    yield Outcome(i, error=error_text(exc))

    def warm_up(self, modules: Sequence[str]) -> None:
        """Have every worker import ``modules`` now, so timing starts with warm workers."""
        for _ in self.map_unordered(_import_modules, [(list(modules),)] * self.workers):
            pass

    def __enter__(self) -> BatchEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _import_modules(modules: list[str]) -> int:
    from importlib import import_module

    for name in modules:
        import_module(name)
    time.sleep(0.2)  # long enough that each worker takes one of the warm-up calls
    return os.getpid()


def _local_init() -> None:
    # Before the task's modules (and NumPy) are imported in this fresh spawned process.
    for name in ONE_THREAD:
        os.environ[name] = "1"
    from server.services.workers import exit_with_parent

    exit_with_parent()  # a killed batch leaves no workers behind


class LocalEngine(BatchEngine):
    """A pool of ``workers`` spawned processes on this machine."""

    name = "local"

    def __init__(self, workers: int) -> None:
        super().__init__(workers)
        self.in_flight = 2 * workers  # the pool runs ``workers`` at once, queues the rest
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_local_init,
        )

    def _submit(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> Future[Any]:
        try:
            return self._pool.submit(fn, *args)
        except BrokenProcessPool:
            # A worker died (its calls failed with the reason); the rest get a fresh pool.
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return self._pool.submit(fn, *args)

    def _wait(self, pending: list[Any]) -> tuple[list[Any], list[Any]]:
        done, still = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
        return list(done), list(still)

    def _result(self, handle: Any) -> Any:
        return handle.result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _check_reachable(address: str, timeout_s: float) -> None:
    """A one-line error unless something listens at ``address`` (host:port, ray://host:port):
    ``ray.init`` on an address that does not answer retries for a minute or more."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise StalkbotError(f"Ray address {address!r} is not host:port (or ray://host:port)")
    try:
        with socket.create_connection((host, int(port)), timeout=min(timeout_s, 5.0)) as conn:
            # Ray's GCS (and its client server) speak gRPC: an HTTP/2 server answers the
            # connection preface with a SETTINGS frame. Anything else would leave ray.init
            # retrying, and Ray's core ends the process when it gives up.
            conn.sendall(HTTP2_PREFACE + HTTP2_EMPTY_SETTINGS)
            head = b""
            while len(head) < 9:
                chunk = conn.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise StalkbotError(f"no Ray cluster answers at {address} ({reason})") from None
    if len(head) < 9 or head[3] != 0x4:
        raise StalkbotError(f"{address} answers, but not as a Ray cluster (not gRPC)")


class _DropMessage(logging.Filter):
    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


def _ray_init(kwargs: dict[str, Any], timeout_s: float, where: str) -> None:
    """``ray.init(**kwargs)`` within ``timeout_s``, or a one-line error."""
    import ray

    failure: list[BaseException] = []

    def connect() -> None:
        try:
            ray.init(**kwargs)
        except BaseException as exc:
            failure.append(exc)

    # Connecting off the main thread is what lets us give up; Ray warns it cannot set its
    # SIGTERM handler there, which matters to no one here.
    quiet = _DropMessage("SIGTERM handler is not set")
    ray_log = logging.getLogger("ray._private.worker")
    ray_log.addFilter(quiet)
    thread = threading.Thread(target=connect, name="stalkbot-ray-init", daemon=True)
    thread.start()
    thread.join(timeout_s)
    ray_log.removeFilter(quiet)
    if thread.is_alive():
        raise StalkbotError(f"Ray at {where} did not answer within {timeout_s:g} s")
    if failure:
        raise StalkbotError(f"cannot start Ray at {where}: {error_text(failure[0])}")


class RayEngine(BatchEngine):
    """One Ray task of one CPU per call; a local Ray of ``workers`` CPUs unless ``address``
    names a cluster. Calls carry their input (``ships_files``): no shared disk is assumed."""

    name = "ray"
    ships_files = True

    def __init__(self, params: EngineParams) -> None:
        super().__init__(params.workers)
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # never report to anyone
        try:
            import ray
        except ImportError:
            raise StalkbotError("the ray engine needs Ray: pip install 'stalkbot[ray]'") from None
        self._ray = ray
        self._remotes: dict[Callable[..., Any], Any] = {}
        if params.address:  # checked even with a Ray running here: the user asked for it
            _check_reachable(params.address, params.connect_timeout_s)
        self._owns = not ray.is_initialized()
        if not self._owns:
            return
        common = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if params.address:
            kwargs = {"address": params.address, **common}
            _ray_init(kwargs, params.connect_timeout_s, params.address)
        else:
            self.in_flight = 2 * params.workers  # Ray's own CPU count caps what runs
            kwargs = {
                "num_cpus": params.workers,
                "object_store_memory": params.object_store_mb * 1024 * 1024,
                "_node_ip_address": "127.0.0.1",
                **common,
            }
            # In this thread: a local Ray started from another thread loses its own GCS.
            try:
                ray.init(**kwargs)
            except Exception as exc:
                raise StalkbotError(f"cannot start a local Ray: {error_text(exc)}") from None

    def _remote(self, fn: Callable[..., Any]) -> Any:
        if fn not in self._remotes:
            # No retries: a call that failed fails its own item, it is not run twice.
            self._remotes[fn] = self._ray.remote(num_cpus=1, max_retries=0)(fn)
        return self._remotes[fn]

    def _submit(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
        return self._remote(fn).remote(*args)

    def _wait(self, pending: list[Any]) -> tuple[list[Any], list[Any]]:
        done, still = self._ray.wait(pending, num_returns=1, timeout=0.5)
        return list(done), list(still)

    def _result(self, handle: Any) -> Any:
        try:
            return self._ray.get(handle)
        except self._ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            raise (cause if isinstance(cause, BaseException) else exc) from None

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()


def open_engine(params: EngineParams) -> BatchEngine:
    """The engine ``params`` names, started (Ray: connected, or a local one started)."""
    if params.engine == "ray":
        return RayEngine(params)
    if params.address:
        raise StalkbotError("--address is for the ray engine")
    return LocalEngine(params.workers)
