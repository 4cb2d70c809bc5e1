"""The FastAPI application: :func:`create_app` builds it from :class:`server.settings.Settings`.

At start-up it creates the data directory, applies the database migrations, marks the jobs a
previous process left running as failed, and starts the job manager (and the robot); at
shutdown it stops them. Every error answers ``{"detail": str}`` but a 422, which answers
FastAPI's validation shape (``detail``: a list of ``{loc, msg, type}``): a value the store
refuses is one too. A user's mistake (:class:`pipeline.errors.StalkbotError`) answers 400
with its message; a job over the bounds on queued and running jobs
(:class:`server.services.jobs.TooManyJobs`) 429 with Retry-After; a request body larger than the
settings allow is refused (413) from its declared size, before it is read. A store that cannot
be reached or written (PostgreSQL down, SQLite locked by another process or read-only) answers
503 in one line, its disk full 507; the data folder full answers 507.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import logging
import re
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import (
    http_exception_handler,
    request_validation_exception_handler,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DataError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from sqlmodel import Session
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from hardware.controller.process import ChildProcess, ControllerProcess
from pipeline.errors import StalkbotError
from server.api import ROUTERS
from server.api.responses import invalid
from server.api.robot_fast import RobotFastPath
from server.services.jobs import JobManager, TooManyJobs
from server.services.robot import RobotService
from server.settings import Settings
from server.store.db import make_engine, migrate, store_failure
from server.store.event_log import EventLog, LoggedEvent
from server.store.jobs import recover
from server.store.writer import ReadingWriter

log = logging.getLogger("stalkbot.server")

WEB = Path(__file__).resolve().parents[1] / "web"
"""The console (``web/``): static files, served at ``/``."""

ASGIApp = Callable[
    [dict[str, Any], Callable[..., Awaitable[Any]], Callable[..., Awaitable[Any]]], Awaitable[None]
]


class BodyLimit:
    """Refuse a request whose declared body is over ``limit_bytes`` (413), or an upload that
    declares no size (411), before any of it is read."""

    def __init__(self, app: ASGIApp, limit_bytes: int) -> None:
        self.app, self.limit = app, limit_bytes

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] in ("POST", "PUT", "PATCH"):
            headers = dict(scope["headers"])
            length = headers.get(b"content-length")
            problem = None
            if length is None:
                if headers.get(b"transfer-encoding", b"").lower() == b"chunked":
                    problem = (
                        411,
                        "send the body with a Content-Length (chunked uploads are refused)",
                    )
            elif not length.isdigit():
                problem = (400, "Content-Length must be a number of bytes")
            elif int(length) > self.limit:
                problem = (
                    413,
                    f"the body is {int(length):,} bytes; the server takes at most "
                    f"{self.limit:,} (STALKBOT_MAX_UPLOAD_BYTES)",
                )
            if problem is not None:
                response = JSONResponse({"detail": problem[1]}, status_code=problem[0])
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


class Console(Mount):
    """The console's static files at ``/``, for every path outside ``/api/``: a path there that
    no route takes is the API's 404 (or its 405 with the methods the path has), in JSON."""

    def matches(self, scope: dict[str, Any]) -> tuple[Match, dict[str, Any]]:
        if scope["type"] == "http" and scope["path"].startswith("/api/"):
            return Match.NONE, {}
        return super().matches(scope)


def allowed_methods(app: FastAPI, path: str) -> set[str]:
    """Every method the API's document has at ``path`` (HEAD with GET): a literal path's own, else
    those of the templates it matches."""
    paths = app.openapi()["paths"]
    if path in paths:  # a literal path (/api/datasets/twin), not a template's id
        matched = [paths[path]]
    else:
        matched = [
            operations
            for template, operations in paths.items()
            if re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", template), path)
        ]
    methods = {m.upper() for operations in matched for m in operations}
    return methods | ({"HEAD"} if "GET" in methods else set())


def operation_id(route: APIRoute) -> str:
    """A route's operationId: its function's name (``get_run``), what a generated client
    calls it."""
    return route.name


def launch_controller(settings: Settings) -> ControllerProcess | None:
    """The robot's controller as a child process, launched (None when ``robot_url`` names
    one started apart)."""
    if settings.robot_url:
        return None
    process = ControllerProcess(settings.robot)
    process.launch()
    return process


def start_robot(
    settings: Settings, process: ControllerProcess | None, events: EventLog
) -> RobotService:
    """The robot's controller, connected: the launched child ``process``, else the one
    ``settings.robot_url`` names; its supervisor's events go to the event log."""

    def store_event(e: dict[str, Any]) -> None:
        events.put(LoggedEvent(str(e["name"]), str(e["to_state"]), str(e.get("detail", ""))))

    if process is None:
        return RobotService.connect_to(
            str(settings.robot_url), settings.robot_token, on_event=store_event
        )
    return RobotService.start_child(process, on_event=store_event)


def launch_safety(settings: Settings, robot: RobotService) -> ChildProcess:
    """The safety path (:mod:`server.safety`) on ``settings.safety_port``, linked to the
    robot's controller, launched (its ``ready`` waits for it)."""
    safety = ChildProcess(
        "server.safety",
        ["--robot-host", robot.host, "--robot-port", str(robot.port)],
        what="safety path",
        host=settings.host,
        port=settings.safety_port,
        env={"STALKBOT_ROBOT_TOKEN": robot.token or "", "DATABASE_URL": settings.database()},
    )
    safety.launch()
    return safety


class RequestLog:
    """One structured log line per HTTP request: method, path, status, milliseconds. Reads
    (GET) log at debug level: the console polls the robot's state many times a second."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status_code = 500

        async def send_and_note(message: dict[str, Any]) -> None:
            nonlocal status_code
            if message["type"] == "http.response.start":
                status_code = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            level = logging.DEBUG if scope["method"] in ("GET", "HEAD") else logging.INFO
            if log.isEnabledFor(level):
                ms = round(1000 * (time.perf_counter() - t0), 2)
                log.log(
                    level,
                    "request",
                    extra={
                        "method": scope["method"],
                        "path": scope["path"],
                        "status": status_code,
                        "ms": ms,
                    },
                )


RETRY_AFTER_S = 5
"""What a 503 for an unavailable store tells a client to wait before trying again (s)."""

STARTER_FIELD = {
    "profile": "s7",
    "seed": 0,
    "frames": 1,
    "scale": 0.1,
    "row_length_m": 4.0,
    "stereo": False,
}
"""The first start's twin field: a 4 m row for the mast camera (S7), one small frame: the
simulated robot needs the field, and its captures image it."""
STARTER_X_M = 1.0


def stand_in_starter_field(app: FastAPI) -> None:
    """Stand the simulated robot in the newest S7 twin field; with no datasets at all, generate
    the starter field first (a job) and stand it there once it is stored."""
    from sqlmodel import select

    from server.api.schemas import TwinCreate
    from server.services.datasets import submit_twin
    from server.services.robot import load_twin_field
    from server.store.models import Dataset, JobStatus

    robot, settings, engine = app.state.robot, app.state.settings, app.state.engine
    if not robot.simulated:
        return

    def stand(dataset_id: int) -> None:
        with Session(engine) as session:
            ds = session.get(Dataset, dataset_id)
            path = None if ds is None else settings.data / ds.path
        if path is None:
            return
        try:
            robot.set_field(load_twin_field(dataset_id, path), STARTER_X_M)
        except StalkbotError as exc:
            log.warning("the robot cannot stand in the starter field: %s", exc)

    with Session(engine) as session:
        field = session.exec(
            select(Dataset)
            .where(Dataset.kind == "twin", Dataset.profile == "s7", Dataset.has_truth)
            .order_by(Dataset.id.desc())  # type: ignore[union-attr]
        ).first()
        anything = session.exec(select(Dataset.id)).first()
    if field is not None:
        stand(int(field.id or 0))
        return
    if anything is not None:
        return
    job = submit_twin(app.state.jobs, settings, TwinCreate(**STARTER_FIELD), None)

    def when_ready() -> None:
        try:
            done = app.state.jobs.wait(int(job.id or 0), timeout_s=600)
        except Exception:  # the server stopped first
            return
        if done.status == JobStatus.done and done.result:
            stand(int(done.result["dataset_id"]))

    threading.Thread(target=when_ready, name="stalkbot-starter-field", daemon=True).start()


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    settings.data.mkdir(parents=True, exist_ok=True)
    # each part is stopped, in reverse order, when the server stops or a later part fails
    with contextlib.ExitStack() as parts:
        controller = launch_controller(settings)  # it starts while the store migrates
        if controller is not None:
            parts.callback(controller.stop)
        engine = make_engine(settings.database())
        parts.callback(engine.dispose)
        migrate(engine)
        failed = recover(engine)
        if failed:
            log.warning("marked jobs of a previous server process failed", extra={"jobs": failed})
        app.state.engine = engine
        app.state.users = {}
        app.state.jobs = jobs = JobManager(
            engine,
            settings.workers,
            settings.data,
            max_jobs_per_user=settings.max_jobs_per_user,
            max_jobs_total=settings.max_jobs_total,
        )
        parts.callback(jobs.close)
        if settings.warm_workers:
            jobs.warm_up()
        app.state.readings = readings = ReadingWriter(engine)
        readings.start()
        parts.callback(readings.close)
        app.state.events = events = EventLog(engine)
        events.start()
        parts.callback(events.close)
        app.state.robot = robot = start_robot(settings, controller, events)
        parts.callback(robot.close)
        app.state.safety = safety = launch_safety(settings, robot)  # ready below
        parts.callback(safety.stop)
        robot.extra_state = lambda: {
            "log_backlog": events.backlog,
            "log_error": events.error,
            "safety_path": safety.exit_reason() is None,
        }
        app.state.robot_plot = None
        app.state.viewer = None  # the 3-D view starts on first use (server/api/viewer.py)
        parts.callback(_close_viewer, app)
        if settings.starter_field:
            stand_in_starter_field(app)
        safety.ready()  # it started while the rest did
        # What the start-up made (the modules, the app, the store's metadata) lives as long as
        # the process; full collections walking it would hold requests back.
        gc.collect()
        gc.freeze()
        yield


def _close_viewer(app: FastAPI) -> None:
    if getattr(app.state, "viewer", None) is not None:
        app.state.viewer.close()


def create_app(settings: Settings | None = None) -> FastAPI:
    """The stalkbot API, serving under ``/api``."""
    app = FastAPI(
        title="stalkbot",
        version="0.1.0",
        summary="Find sorghum stalks in stereo point clouds, grasp them, measure rind strength.",
        lifespan=_lifespan,
        generate_unique_id_function=operation_id,
    )
    app.state.settings = settings or Settings()
    for router in ROUTERS:
        app.include_router(router, prefix="/api")

    @app.exception_handler(StalkbotError)
    async def _user_error(request: Request, exc: StalkbotError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(TooManyJobs)
    async def _too_many_jobs(request: Request, exc: TooManyJobs) -> JSONResponse:
        headers = {"Retry-After": str(exc.retry_after_s)}
        return JSONResponse({"detail": exc.detail}, status_code=429, headers=headers)

    @app.exception_handler(DataError)
    async def _unstorable(request: Request, exc: DataError) -> JSONResponse:
        # PostgreSQL refuses what SQLite keeps: a NUL character in a text, a text longer than
        # its column (a file name), a number out of its column's range
        reason = str(getattr(exc, "orig", None) or exc).splitlines()[0]
        return await _invalid(request, invalid(("body",), f"a value cannot be stored: {reason}"))

    @app.exception_handler(OperationalError)
    @app.exception_handler(PoolTimeout)
    async def _store_down(request: Request, exc: OperationalError | PoolTimeout) -> JSONResponse:
        failure = store_failure(exc)
        if failure is None:
            raise exc
        code, detail = failure
        # one line, not a traceback per request while the store is out
        log.warning("the store refused a request", extra={"path": request.url.path, "why": detail})
        headers = {"Retry-After": str(RETRY_AFTER_S)} if code == 503 else None
        return JSONResponse({"detail": detail}, status_code=code, headers=headers)

    @app.exception_handler(OSError)
    async def _disk_full(request: Request, exc: OSError) -> JSONResponse:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise exc
        log.warning("the data folder is full", extra={"path": request.url.path})
        detail = "the data folder is full; free space, then try again"
        return JSONResponse({"detail": detail}, status_code=507)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        try:
            return await request_validation_exception_handler(request, exc)
        except ValueError:  # the input held NaN or an infinity, which JSON cannot echo back
            errors = [{k: v for k, v in e.items() if k != "input"} for e in exc.errors()]
            return JSONResponse({"detail": jsonable_encoder(errors)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 405:  # Starlette's Allow names the first route of the path only
            allow = ", ".join(sorted(allowed_methods(app, request.url.path)))
            exc = StarletteHTTPException(405, exc.detail, headers={"Allow": allow})
        return await http_exception_handler(request, exc)

    # the console's static files at /, after the API's routes so they never shadow one
    app.router.routes.append(Console("/", StaticFiles(directory=WEB, html=True), name="console"))
    app.add_middleware(RobotFastPath)  # inside the body limit, outside the routers
    app.add_middleware(BodyLimit, limit_bytes=app.state.settings.max_upload_bytes)
    app.add_middleware(RequestLog)
    return app
