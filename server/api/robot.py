"""``/api/robot``: the state (and its WebSocket stream), the e-stop (anyone, always), reset,
heartbeat, and the motions as jobs: drive along the row, jog a joint, measure a stalk (the
field and the capture are in :mod:`server.api.robot_field`).

``POST /api/robot/measure`` takes a target in the robot frame, a run's grasp point, or a
label; the routine's reading is stored (automated, with its force trace) with the stalk's label
and the plot, in the same transaction that ends the job.
"""

from __future__ import annotations

import asyncio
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
from pydantic import BaseModel, ConfigDict, Field, model_validator
from sqlmodel import Session

from hardware.reach import to_robot
from pipeline.errors import StalkbotError
from server.api.labels import TYPICAL_RADIUS_M
from server.deps import CurrentUser, JobsDep, Operator, SessionDep, one_or_404
from server.schemas import MAX_ID, Finite, Id, JobStarted, Vec3
from server.security import hash_token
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
    Run,
    User,
)

router = APIRouter(prefix="/robot", tags=["robot"])


class RobotState(BaseModel):
    """The robot now: supervisor ``state`` (unconfigured, inactive, active, fault, estopped)
    and the fault or e-stop's name, what motion runs, joints ``q`` (stage height m, shoulder
    rad, elbow rad) and their rates, the platform's pose along the row (m, rad), the plunger's
    travel (m), whether something is gripped, the field it stands in, the operator heartbeat's
    age (s) and the snapshot's time (UNIX s)."""

    state: str
    fault: str | None
    busy: str | None
    q: list[float]
    qd: list[float]
    x_m: float
    y_m: float
    yaw_rad: float
    plunger_m: float | None
    force_n: float | None
    gripping: bool | None
    field_dataset_id: int | None
    heartbeat_age_s: float
    t: float


class Ack(BaseModel):
    ok: bool = True
    state: str


class MoveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    x: Finite = Field(description="position along the row to drive to, metres (world x)")
    plot_id: Id | None = Field(None, description="the plot the robot is in (for readings)")


class JogRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    joint: int = Field(ge=0, le=2, description="0 the stage (m), 1 the shoulder, 2 the elbow (rad)")
    delta: Finite = Field(ge=-0.5, le=0.5, description="how far: m for the stage, rad otherwise")


class MeasureRequest(BaseModel):
    """One of: ``target`` (robot frame, metres), ``run_id`` with ``grasp_index``, or
    ``label_id``."""

    model_config = ConfigDict(extra="forbid")

    target: Vec3 | None = None
    run_id: Id | None = None
    grasp_index: int | None = Field(None, ge=0, le=MAX_ID)
    label_id: Id | None = None
    plot_id: Id | None = None

    @model_validator(mode="after")
    def _one(self) -> MeasureRequest:
        given = [self.target is not None, self.run_id is not None, self.label_id is not None]
        if sum(given) != 1:
            raise ValueError("give one of target, run_id (with grasp_index) or label_id")
        if (self.run_id is None) != (self.grasp_index is None):
            raise ValueError("run_id and grasp_index go together")
        return self


def robot_service(request: Request) -> Any:
    return request.app.state.robot


def _ack(request: Request) -> Ack:
    return Ack(state=robot_service(request).state()["state"])


def record_event(session: Session, name: str, state: str, user: User, detail: str = "") -> None:
    session.add(RobotEvent(name=name, state=state, detail=detail, user_id=user.id))
    session.commit()


@router.get("/state", response_model=RobotState)
async def robot_state(request: Request, user: CurrentUser) -> Response:
    """The latest state snapshot (refreshed at 50 Hz, 250 Hz during motions)."""
    return Response(robot_service(request).state_json(), media_type="application/json")


@router.post("/estop", response_model=Ack)
def estop(request: Request, session: SessionDep, user: CurrentUser) -> Ack:
    """Stop now: zero velocity is commanded at once and the e-stop latches. Any user, always."""
    robot_service(request).estop(f"e-stop by {user.name}")
    ack = _ack(request)
    record_event(session, "estop", ack.state, user, "api")
    return ack


@router.post("/reset", response_model=Ack)
def reset(request: Request, session: SessionDep, user: Operator) -> Ack:
    """Leave an e-stop or a fault (the robot is then inactive until a motion activates it)."""
    try:
        robot_service(request).reset()
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    ack = _ack(request)
    record_event(session, "reset", ack.state, user)
    return ack


@router.post("/heartbeat", response_model=Ack)
def heartbeat(request: Request, user: Operator) -> Ack:
    """The operator is watching: a motion stops if these stop for longer than the
    supervisor's heartbeat timeout (0.5 s)."""
    robot_service(request).heartbeat()
    return _ack(request)


def refuse_if_stopped(request: Request) -> None:
    snap = robot_service(request).state()
    if snap["state"] in ("estopped", "fault"):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the robot is {snap['state']} ({snap['fault']}); reset it first",
        )
    if snap["busy"] is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"the robot is busy: {snap['busy']}")


@router.post("/move", response_model=JobStarted, status_code=status.HTTP_202_ACCEPTED)
def move(
    body: MoveRequest, request: Request, session: SessionDep, user: Operator, jobs: JobsDep
) -> JobStarted:
    """Drive along the row to ``x`` (a job; the arm stays home)."""
    refuse_if_stopped(request)
    if body.plot_id is not None:
        one_or_404(session, Plot, body.plot_id, "plot")
    robot = robot_service(request)
    request.app.state.robot_plot = body.plot_id

    def drive(x: float, *, progress: Any, cancel: Any) -> dict[str, float]:
        return {"x_m": robot.drive(x, progress=progress, cancel=cancel)}

    def store(s: Session, job: Job, where: dict[str, float]) -> dict[str, float]:
        return where

    job = jobs.submit(
        "move", drive, (body.x,), store, where="thread", params=body.model_dump(), user_id=user.id
    )
    return JobStarted(id=int(job.id or 0), status=job.status)


@router.post("/jog", response_model=JobStarted, status_code=status.HTTP_202_ACCEPTED)
def jog(body: JogRequest, request: Request, user: Operator, jobs: JobsDep) -> JobStarted:
    """Move one joint a little (a job); refused while e-stopped, faulted or busy."""
    refuse_if_stopped(request)
    robot = robot_service(request)
    try:
        robot.check_jog(body.joint, body.delta)
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc

    def move(joint: int, delta: float, *, progress: Any, cancel: Any) -> dict[str, Any]:
        return {"q": robot.jog(joint, delta, progress=progress, cancel=cancel)}

    def store(s: Session, job: Job, where: dict[str, Any]) -> dict[str, Any]:
        return where

    job = jobs.submit(
        "jog", move, (body.joint, body.delta), store, where="thread", params=body.model_dump(),
        user_id=user.id,
    )  # fmt: skip
    return JobStarted(id=int(job.id or 0), status=job.status)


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


@router.post("/measure", response_model=JobStarted, status_code=status.HTTP_202_ACCEPTED)
def measure(
    body: MeasureRequest, request: Request, session: SessionDep, user: Operator, jobs: JobsDep
) -> JobStarted:
    """Grip the stalk at the target and take a penetrometer reading (a job whose result is
    the stored reading). Refused while the robot is e-stopped, faulted or busy."""
    refuse_if_stopped(request)
    robot = robot_service(request)
    target, label_id = _target(session, body, robot)
    plot_id = body.plot_id if body.plot_id is not None else request.app.state.robot_plot
    if plot_id is not None:
        one_or_404(session, Plot, plot_id, "plot")
    if label_id is None and body.run_id is not None:
        label_id = _proposed_label(session, body, user)

    def routine(t: Any, *, progress: Any, cancel: Any) -> dict[str, Any]:
        return dict(robot.measure(t, progress=progress, cancel=cancel).model_dump(mode="json"))

    def store(s: Session, job: Job, reading: dict[str, Any]) -> dict[str, Any]:
        row = Reading(
            source=ReadingSource.automated,
            force_n=reading.get("peak_force_n"),
            diameter_m=reading.get("diameter_m"),
            label_id=label_id,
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

    job = jobs.submit(
        "measure",
        routine,
        (target,),
        store,
        where="thread",
        params={**body.model_dump(), "target_robot_m": target.tolist()},
        user_id=user.id,
    )
    return JobStarted(id=int(job.id or 0), status=job.status)


def _proposed_label(session: Session, body: MeasureRequest, user: User) -> int | None:
    """A run's grasp point measured: its stalk becomes a proposed label of the run's cloud, so
    the reading has a stalk to belong to (a labeller reviews it)."""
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
    session.commit()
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
    parameter or the ``Authorization`` header."""
    header = websocket.headers.get("authorization", "")
    presented = token or (header[7:] if header.lower().startswith("bearer ") else None)
    app = websocket.app
    if presented is None:
        await websocket.close(code=4401, reason="a token is needed (?token=...)")
        return
    digest = hash_token(presented)
    if digest not in app.state.users:
        with Session(app.state.engine) as session:
            user = session.query(User).filter(User.token_hash == digest).first()  # type: ignore[arg-type]
        if user is None:
            await websocket.close(code=4401, reason="unknown token")
            return
    await websocket.accept()
    period = 1.0 / rate_hz
    robot = app.state.robot
    clock = asyncio.get_running_loop().time
    due = clock()
    try:
        while True:
            await websocket.send_text(robot.state_json())
            # on a schedule, not a sleep after each send (that ran at 1 / (period + send time));
            # a client that fell a whole period behind skips the missed messages
            due = max(due + period, clock() - period)
            await asyncio.sleep(max(0.0, due - clock()))
    except (WebSocketDisconnect, RuntimeError):
        return
