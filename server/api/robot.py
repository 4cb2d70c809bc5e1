"""``/api/robot``: the state (and its WebSocket stream), the e-stop (anyone, always), reset,
heartbeat, and the motions as jobs: drive along the row, jog a joint, measure a stalk (the
field and the capture are in :mod:`server.api.robot_field`).

``POST /api/robot/measure`` takes a target in the robot frame, a run's grasp point, or a
label; the routine's reading is stored (automated, with its force trace) with the stalk's label
and the plot, in the same transaction that ends the job.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Annotated, Any

import numpy as np
from fastapi import (
    APIRouter,
    HTTPException,
    Query,
    Request,
    Response,
    WebSocket,
    WebSocketDisconnect,
    status,
)
from fastapi.concurrency import run_in_threadpool
from sqlmodel import Session, select

from hardware.controller.client import Motion
from hardware.reach import to_robot
from pipeline.errors import StalkbotError
from server.api.deps import CurrentUser, JobsDep, Operator, PagingDep, SessionDep, one_or_404
from server.api.responses import BODY, JOB, OPERATOR, ROBOT, SIGNED_IN, answers, conflict, not_found
from server.api.robot_deps import latch_estop, log_event, robot_service, started
from server.api.robot_models import (
    Ack,
    EstopAck,
    JogRequest,
    LoopHistograms,
    MeasureRequest,
    MoveRequest,
    RobotState,
    SafetyPath,
)
from server.api.schemas import TYPICAL_RADIUS_M, JobStarted, Page, RobotEventPublic
from server.services.robot import RobotService, reading_from
from server.store.models import (
    Cloud,
    Job,
    JobStatus,
    Label,
    LabelStatus,
    Plot,
    Reading,
    ReadingSource,
    RobotEvent,
    Role,
    Run,
    User,
)
from server.store.users import hash_token

log = logging.getLogger("stalkbot.robot")
router = APIRouter(prefix="/robot", tags=["robot"], responses=SIGNED_IN)


@router.get("/state", response_model=RobotState)
async def robot_state(request: Request, user: CurrentUser) -> Response:
    """The latest state snapshot (the controller sends 50 a second)."""
    return Response(robot_service(request).state_json(), media_type="application/json")


@router.get("/safety", response_model=SafetyPath)
async def safety_path(request: Request, user: CurrentUser) -> SafetyPath:
    """The safety path's address: ``POST {url}/estop``, ``POST {url}/heartbeat``,
    ``{url}/ws``; the console sends its e-stop and heartbeats there first."""
    safety = request.app.state.safety
    alive = safety.exit_reason() is None
    host = request.url.hostname or request.app.state.settings.host
    host = f"[{host}]" if ":" in host else host
    return SafetyPath(url=f"http://{host}:{safety.port}" if alive else None, alive=alive)


@router.get("/loop", response_model=LoopHistograms, responses=conflict("no controller"))
def loop(request: Request, user: CurrentUser) -> LoopHistograms:
    """The controller loop's histograms of periods and lateness since it started (the state
    carries their percentiles); two of them apart give the distribution in between."""
    try:
        return LoopHistograms.model_validate(robot_service(request).loop())
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.post("/estop", response_model=EstopAck, responses=BODY)
async def estop(request: Request, user: CurrentUser) -> EstopAck:
    """Stop now: the controller latches the e-stop and commands zero velocity before it
    answers. Any user, always; the database is not involved."""
    return await latch_estop(request.app, user)


@router.post("/reset", response_model=Ack, responses=answers(OPERATOR, BODY, ROBOT))
def reset(request: Request, user: Operator) -> Ack:
    """Leave an e-stop or a fault (the robot is then inactive until a motion activates it); a
    controller (or a safety path) that was lost is started again."""
    robot = robot_service(request)
    safety = request.app.state.safety
    try:
        robot.reset()
        if safety.exit_reason() is not None:
            log.warning("the safety path had ended (%s): starting it again", safety.exit_reason())
            safety.start()
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    state = str(robot.state()["state"])
    log_event(request, "reset", state, user)
    return Ack(state=state)


@router.post("/heartbeat", response_model=Ack, responses=answers(OPERATOR, BODY, ROBOT))
async def heartbeat(request: Request, user: Operator) -> Ack:
    """The operator is watching: a motion stops if these stop for longer than the
    supervisor's heartbeat timeout (0.5 s). Passed straight to the controller."""
    robot = robot_service(request)
    try:
        robot.heartbeat()
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return Ack(state=robot.state()["state"])


@router.get("/events", response_model=Page[RobotEventPublic])
def events(session: SessionDep, user: CurrentUser, paging: PagingDep) -> Page[RobotEventPublic]:
    """The robot's event log, newest first: supervisor transitions and faults, and the
    operators' e-stops, resets and fields."""
    query = select(RobotEvent).order_by(RobotEvent.id.desc())  # type: ignore[union-attr]
    rows, total = paging.page(session, query)
    return Page(items=[RobotEventPublic.model_validate(r) for r in rows], total=total)


def _job_of(
    jobs: Any,
    kind: str,
    robot: RobotService,
    motion: Motion,
    store: Any,
    params: dict[str, Any],
    user: User,
) -> JobStarted:
    """The job that waits for a started motion to end (its progress and cancel the job's)."""

    def wait(*, progress: Any, cancel: Any) -> dict[str, Any]:
        return robot.finish(motion, progress=progress, cancel=cancel)

    try:
        job = jobs.submit(kind, wait, (), store, where="thread", params=params, user_id=user.id)
    except BaseException:
        robot.abandon(motion)  # no job to follow it or cancel it: it must not run on
        raise
    return JobStarted(id=int(job.id or 0), status=job.status)  # fmt: skip


def _as_is(s: Session, job: Job, result: dict[str, Any]) -> dict[str, Any]:
    return result


@router.post(
    "/move",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, BODY, JOB, ROBOT, not_found("the plot named does not exist")),
)
def move(
    body: MoveRequest, request: Request, session: SessionDep, user: Operator, jobs: JobsDep
) -> JobStarted:
    """Drive along the row to ``x`` (a job; the arm stays home). Refused at once while the
    robot is e-stopped, faulted or busy, or for an ``x`` outside its field."""
    if body.plot_id is not None:
        one_or_404(session, Plot, body.plot_id, "plot")
    robot = robot_service(request)
    motion = started(robot, "move", x_m=body.x)
    request.app.state.robot_plot = body.plot_id
    return _job_of(jobs, "move", robot, motion, _as_is, body.model_dump(), user)


@router.post(
    "/jog",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, BODY, JOB, ROBOT),
)
def jog(body: JogRequest, request: Request, user: Operator, jobs: JobsDep) -> JobStarted:
    """Move one joint a little (a job); refused at once while e-stopped, faulted or busy, or
    past the joint's limits."""
    robot = robot_service(request)
    motion = started(robot, "jog", joint=body.joint, delta=body.delta)
    return _job_of(jobs, "jog", robot, motion, _as_is, body.model_dump(), user)


def _target(session: Session, body: MeasureRequest, robot: Any) -> tuple[Any, int | None]:
    """The target in the robot frame, and the label of the stalk it is on (if known)."""
    if body.target is not None:
        return np.asarray(body.target, dtype=np.float64), None
    if body.label_id is not None:
        label = one_or_404(session, Label, body.label_id, "label")
        cloud = one_or_404(session, Cloud, label.cloud_id, "cloud")
        if cloud.pose is None:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"cloud {cloud.id} has no pose: the robot cannot place label "
                f"{label.id}; measure a target in the robot frame instead",
            )
        mid = (np.asarray(label.base) + np.asarray(label.top)) / 2.0
        return to_robot(mid, cloud.pose, robot.pose)[0], label.id
    run = one_or_404(session, Run, body.run_id or 0, "run")
    job = session.get(Job, run.id)
    if job is None or job.status != JobStatus.done or not job.result:
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run.id} has not finished")
    points = job.result.get("grasp_points") or []
    k = int(body.grasp_index or 0)
    if not 0 <= k < len(points):
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"run {run.id} has {len(points)} grasp point(s); no index {k}",
        )
    cloud = None if run.cloud_id is None else session.get(Cloud, run.cloud_id)
    if cloud is None or cloud.pose is None:
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"run {run.id}'s cloud has no pose: the robot cannot place it"
        )
    point = np.asarray(points[k]["position"], dtype=np.float64)
    return to_robot(point, cloud.pose, robot.pose)[0], None


@router.post(
    "/measure",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(
        OPERATOR,
        BODY,
        JOB,
        not_found("the run, its grasp point, the label, its cloud or the plot does not exist"),
        conflict(
            "the robot refused (e-stopped, faulted, busy, out of reach), the run has not "
            "finished, or the cloud has no pose to place the target by"
        ),
    ),
)
def measure(
    body: MeasureRequest, request: Request, session: SessionDep, user: Operator, jobs: JobsDep
) -> JobStarted:
    """Grip the stalk at the target and take a penetrometer reading (a job whose result is
    the stored reading). Refused at once while the robot is e-stopped, faulted or busy, or
    for a target the arm cannot reach."""
    robot = robot_service(request)
    target, label_id = _target(session, body, robot)
    plot_id = body.plot_id if body.plot_id is not None else request.app.state.robot_plot
    if plot_id is not None:
        one_or_404(session, Plot, plot_id, "plot")
    motion = started(robot, "measure", target_robot_m=[float(v) for v in target])

    def store(s: Session, job: Job, result: dict[str, Any]) -> dict[str, Any]:
        reading = reading_from(result)
        stalk = label_id
        if stalk is None and body.run_id is not None:
            stalk = _proposed_label(s, body, user)
        row = Reading(
            source=ReadingSource.automated,
            force_n=reading.get("peak_force_n"),
            diameter_m=reading.get("diameter_m"),
            label_id=stalk,
            plot_id=plot_id,
            force_trace_n=reading.get("force_trace_n"),
            trace_t_s=reading.get("trace_t_s"),
            outcome=reading.get("outcome"),
            notes=reading.get("reason", ""),
            taken_by=user.name,
            user_id=user.id,
            job_id=job.id,
        )
        s.add(row)
        s.flush()
        return {
            "reading_id": row.id,
            **{k: v for k, v in reading.items() if k not in ("force_trace_n", "trace_t_s")},
        }

    params = {**body.model_dump(), "target_robot_m": target.tolist()}
    return _job_of(jobs, "measure", robot, motion, store, params, user)


def _proposed_label(session: Session, body: MeasureRequest, user: User) -> int | None:
    """A run's grasp point measured: its stalk becomes a proposed label of the run's cloud, so
    the reading has a stalk to belong to (a labeller reviews it); added in the transaction that
    stores the reading, so a routine that never ran leaves no label."""
    run = session.get(Run, body.run_id)
    job = None if run is None else session.get(Job, run.id)
    if run is None or job is None or run.cloud_id is None or not job.result:
        return None
    point = job.result["grasp_points"][int(body.grasp_index or 0)]
    stalks = job.result.get("stalks") or []
    if point.get("stalk") is None or not 0 <= point["stalk"] < len(stalks):
        return None
    s = stalks[point["stalk"]]
    label = Label(
        cloud_id=run.cloud_id,
        base=list(s["base"]),
        top=list(s["top"]),
        radius_m=s.get("radius") or TYPICAL_RADIUS_M,
        status=LabelStatus.proposed,
        author_id=user.id,
    )
    session.add(label)
    session.flush()
    return label.id


@router.websocket("/ws")
async def state_stream(
    websocket: WebSocket,
    token: Annotated[
        str | None,
        Query(description="the bearer token (browsers cannot send a header on a WebSocket)"),
    ] = None,
    rate_hz: Annotated[float, Query(ge=1.0, le=50.0)] = 50.0,
) -> None:
    """The state as JSON messages at ``rate_hz`` (up to 50 Hz); the token as a query
    parameter or the ``Authorization`` header. The client may send ``{"op": "estop"}`` (any
    user) and ``{"op": "heartbeat"}`` (operators) on it: each goes straight to the controller
    and is answered ``{"type": "ack", "op", "ok", "state"}`` (an e-stop once latched)."""
    header = websocket.headers.get("authorization", "")
    presented = token or (header[7:] if header.lower().startswith("bearer ") else None)
    app = websocket.app
    if presented is None:
        await websocket.close(code=4401, reason="a token is needed (?token=...)")
        return
    digest = hash_token(presented)
    user = app.state.users.get(digest)
    if user is None:
        user = await run_in_threadpool(_user_of, app.state.engine, digest)
        if user is None:
            await websocket.close(code=4401, reason="unknown token")
            return
        app.state.users[digest] = user
    await websocket.accept()
    commands = asyncio.create_task(_commands(websocket, user))
    period = 1.0 / rate_hz
    robot: RobotService = app.state.robot
    clock = asyncio.get_running_loop().time
    due = clock()
    try:
        while not commands.done():
            await websocket.send_text(robot.state_json())
            # on a schedule, not a sleep after each send (that ran at 1 / (period + send time));
            # a client that fell a whole period behind skips the missed messages
            due = max(due + period, clock() - period)
            await asyncio.sleep(max(0.0, due - clock()))
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        commands.cancel()


def _user_of(engine: Any, digest: str) -> User | None:
    with Session(engine) as session:
        user = session.exec(select(User).where(User.token_hash == digest)).first()
        if user is not None:
            session.expunge(user)
        return user


async def _commands(websocket: WebSocket, user: User) -> None:
    """What the client sends on the state stream: e-stops and heartbeats, answered."""
    robot: RobotService = websocket.app.state.robot
    operator = Role(user.role).rank >= Role.operator.rank
    try:
        while True:
            text = await websocket.receive_text()
            try:
                op = json.loads(text).get("op")
            except (ValueError, AttributeError):
                op = None
            if op == "estop":
                ack = await latch_estop(websocket.app, user)
                reply: dict[str, Any] = {"type": "ack", "op": op, **ack.model_dump()}
            elif op == "heartbeat" and operator:
                try:
                    robot.heartbeat()
                    reply = {"type": "ack", "op": op, "ok": True, "state": robot.state()["state"]}
                except StalkbotError as exc:
                    reply = {"type": "ack", "op": op, "ok": False, "error": str(exc)}
            elif op == "heartbeat":
                why = f"{user.name} is a {user.role}; heartbeats need an operator"
                reply = {"type": "ack", "op": op, "ok": False, "error": why}
            else:
                why = 'send {"op": "estop"} or {"op": "heartbeat"}'
                reply = {"type": "ack", "op": op, "ok": False, "error": why}
            await websocket.send_text(json.dumps(reply))
    except (WebSocketDisconnect, RuntimeError):
        return
