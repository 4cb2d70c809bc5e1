"""``/api/robot/field`` and ``/api/robot/capture``: the twin field the simulated robot stands in,
and the mast camera's sweep there.

``POST /api/robot/capture`` drives the mast camera's sweep (five frames 0.1 m apart, as
pipeline C takes them), then renders the frames the simulated S7 saw of the field at those
poses as a new dataset (with odometry); the robot stands at the last frame, where pipeline C
prunes grasp points by the arm's reach.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field
from sqlmodel import Session

from pipeline.errors import StalkbotError
from pipeline.twin.request import TwinRequest
from server.api.deps import JobsDep, Operator, SessionDep, SettingsDep, one_or_404
from server.api.responses import BODY, JOB, OPERATOR, SIGNED_IN, answers, conflict, not_found
from server.api.robot_deps import log_event, robot_service, started
from server.api.robot_models import RobotState
from server.api.schemas import Finite, Id, Integer, JobStarted
from server.store.datasets import record_dataset
from server.store.models import Dataset, Job

router = APIRouter(prefix="/robot", tags=["robot"], responses=SIGNED_IN)


class FieldRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    dataset_id: Id = Field(description="a twin dataset: the field the simulated robot stands in")
    x: Finite | None = Field(None, description="where along the row (m); default: where it is")


MAX_SWEEP_FRAMES = 20


class CaptureRequest(BaseModel):
    """A sweep of the mast camera: ``frames`` frames 0.1 m apart at image ``scale`` (a
    fraction of the camera's full resolution), with OpenCV ``stereo`` clouds if asked."""

    model_config = ConfigDict(extra="forbid")

    frames: Integer = Field(TwinRequest.model_fields["frames"].default, ge=1, le=MAX_SWEEP_FRAMES)
    scale: Finite = Field(TwinRequest.model_fields["scale"].default, gt=0.0, le=1.0)
    stereo: bool = Field(False, strict=True)


@router.post(
    "/field",
    response_model=RobotState,
    responses=answers(
        OPERATOR,
        BODY,
        not_found("the dataset named does not exist"),
        conflict("the robot is not simulated, the dataset has no truth, or it cannot stand there"),
    ),
)
def stand_in_field(
    body: FieldRequest,
    request: Request,
    session: SessionDep,
    user: Operator,
    settings: SettingsDep,
) -> Response:
    """Stand the simulated robot in the twin field of a dataset (its stalks to grip, its leaves
    to miss), at ``x`` along the row; captures then image that field."""
    from server.services.robot import load_twin_field

    dataset = one_or_404(session, Dataset, body.dataset_id, "dataset")
    robot = robot_service(request)
    if not robot.simulated:
        raise HTTPException(status.HTTP_409_CONFLICT, "only the simulated robot stands in a field")
    if not dataset.has_truth:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"dataset {dataset.id} ({dataset.kind}) has no truth: stand the robot in a twin field",
        )
    try:
        field = load_twin_field(int(dataset.id or 0), settings.data / dataset.path)
        robot.set_field(field, body.x)
    except StalkbotError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    log_event(request, "field", robot.state()["state"], user, f"dataset {dataset.id}")
    return Response(robot.state_json(), media_type="application/json")


@router.post(
    "/capture",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(
        OPERATOR,
        BODY,
        JOB,
        not_found("the dataset of the robot's field no longer exists"),
        conflict(
            "the robot refused (e-stopped, faulted, busy), stands in no S7 field, or the sweep "
            "would leave the row"
        ),
    ),
)
def capture(
    body: CaptureRequest,
    request: Request,
    session: SessionDep,
    user: Operator,
    jobs: JobsDep,
    settings: SettingsDep,
) -> JobStarted:
    """Sweep the mast camera along the row from where the robot is and store the frames as a
    dataset (a job whose result names it). Refused while the robot is e-stopped, faulted or
    busy, outside a twin field, or too near the row's end for the sweep."""
    import uuid

    from hardware.reach import MAST_CAMERA_IN_ROBOT, robot_pose
    from pipeline.twin.cameras import PROFILES
    from pipeline.twin.generate import first_frame_range_m
    from server.services.tasks import capture_sweep

    robot = robot_service(request)
    field = robot.field
    if field is None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            "the robot stands in no field: POST /api/robot/field with a twin dataset first",
        )
    if field.profile != "s7":
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the robot's mast camera is the S7 (thesis 7.2); its field was generated with "
            f"the {field.profile} camera: stand it in a field of profile s7",
        )
    source = one_or_404(session, Dataset, field.dataset_id, "dataset")
    prof = PROFILES[field.profile]
    span = (body.frames - 1) * prof.step_m
    x_robot = float(robot.pose[0, 3])
    first_x = x_robot + float(MAST_CAMERA_IN_ROBOT[0, 3])
    lo, hi = first_frame_range_m(prof, body.frames, field.x_range_m[1])
    if not lo <= first_x <= hi:
        offset = float(MAST_CAMERA_IN_ROBOT[0, 3])
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"a {body.frames}-frame sweep from x {x_robot:.2f} m leaves the row: move the robot "
            f"to between {lo - offset:.2f} and {hi - offset:.2f} m first",
        )
    motion = started(robot, "sweep", distance_m=span)
    rel = f"datasets/{uuid.uuid4().hex}"
    (settings.data / "datasets").mkdir(parents=True, exist_ok=True)
    field_dir = str(settings.data / source.path)

    def sweep(*, progress: Any, cancel: Any) -> dict[str, Any]:
        x0, x1 = robot.finish(motion, cancel=cancel)["x_m"]
        facts: dict[str, Any] = jobs.in_worker(
            capture_sweep,
            (field_dir, str(settings.data / rel), body.frames, body.scale, body.stereo, first_x),
            cancel,
        )
        if abs(float(robot.pose[0, 3]) - x1) < 1e-6 and robot.state()["busy"] is None:
            # the twin's true path wanders a little: the robot stands where its last frame was
            robot.place(robot_pose(np.asarray(facts["frames"][-1]["pose"])))
        facts["x_m"] = (x0, x1)
        return facts

    def store(s: Session, job: Job, facts: dict[str, Any]) -> dict[str, Any]:
        x0, x1 = facts["x_m"]
        name = f"capture x {x0:.2f}-{x1:.2f} m in dataset {source.id}"
        ds = record_dataset(s, job, facts, rel, name, "capture")
        return {"dataset_id": ds.id, "x_m": [x0, x1]}

    try:
        job = jobs.submit(
            "capture",
            sweep,
            (),
            store,
            where="thread",
            params={**body.model_dump(), "field_dataset_id": source.id, "x_m": x_robot},
            user_id=user.id,
        )
    except BaseException:
        robot.abandon(motion)  # no job to follow it or cancel it: it must not run on
        raise
    return JobStarted(id=int(job.id or 0), status=job.status)
