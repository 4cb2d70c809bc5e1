"""``/api/runs``: detection runs on a stored cloud or a dataset, as jobs.

``POST`` checks the input and the parameters at once (a bad one is a 4xx, nothing is queued),
then queues the run; its id is its job's. When the run ends, its result JSON, its stalks as
detection rows and, for a dataset, the stitched cloud it ran on are stored in one transaction.
"""

import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.responses import FileResponse
from sqlmodel import Session, select
from starlette.background import BackgroundTask

from pipeline.errors import StalkbotError
from server.api.deps import (
    CurrentUser,
    JobsDep,
    Operator,
    PagingDep,
    RunDep,
    SessionDep,
    SettingsDep,
    one_or_404,
)
from server.api.responses import (
    BODY,
    JOB,
    OPERATOR,
    PATH_ID,
    SIGNED_IN,
    answers,
    binary_file,
    conflict,
    not_found,
)
from server.api.schemas import JobStarted, Page, QueryId, RunCreate, RunPublic
from server.services.tasks import detect_on_cloud, detect_on_dataset
from server.store.models import Cloud, Dataset, Job, JobStatus, Run
from server.store.runs import store_run_output

router = APIRouter(prefix="/runs", tags=["runs"], responses=SIGNED_IN)


def run_public(run: Run, job: Job) -> RunPublic:
    result = job.result if job.status == JobStatus.done else None
    return RunPublic(
        id=run.id,
        status=job.status,
        progress=job.progress,
        message=job.message,
        pipeline=run.pipeline,
        cloud_id=run.cloud_id,  # type: ignore[arg-type]
        dataset_id=run.dataset_id,
        params=run.params,
        timings_s=run.timings_s,
        result=result,
        error=job.error,
        created_at=job.created_at,  # type: ignore[arg-type]
        finished_at=job.finished_at,
    )


@router.post(
    "",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, BODY, JOB, not_found("the cloud or dataset named does not exist")),
)
def start_run(
    body: RunCreate, session: SessionDep, user: Operator, jobs: JobsDep, settings: SettingsDep
) -> JobStarted:
    """Queue a detection run; poll ``GET /api/runs/{id}`` (or ``/api/jobs/{id}``)."""
    params = body.model()  # validated once, with the request: it goes to the worker as it is
    up = None if body.up is None else list(body.up)
    record = {"preset": body.preset, **params.model_dump(mode="json")}
    if body.cloud_id is not None:
        cloud = one_or_404(session, Cloud, body.cloud_id, "cloud")
        fn, args = (
            detect_on_cloud,
            (body.pipeline, params, str(settings.data / cloud.path), up),
        )
    else:
        dataset = one_or_404(session, Dataset, body.dataset_id or 0, "dataset")
        stitched = f"clouds/{uuid.uuid4().hex}.ply"
        (settings.data / "clouds").mkdir(parents=True, exist_ok=True)
        fn, args = (
            detect_on_dataset,
            (
                body.pipeline,
                params,
                str(settings.data / dataset.path),
                str(settings.data / stitched),
                up,
            ),
        )

    def prepare(s: Session, job: Job) -> None:
        s.add(
            Run(
                id=job.id,
                pipeline=body.pipeline,
                params=record,
                cloud_id=body.cloud_id,
                dataset_id=body.dataset_id,
            )
        )

    def store(s: Session, job: Job, value: dict[str, Any]) -> dict[str, Any]:
        run = s.get(Run, job.id)
        assert run is not None
        stitched = value.get("stitched")
        rel = None
        if stitched is not None:
            rel = str(settings.data.joinpath(stitched["path"]).relative_to(settings.data))
        store_run_output(s, run, value, stitched_path=rel, user_id=job.user_id)
        return value["result"]  # type: ignore[no-any-return]

    job = jobs.submit(
        "run",
        fn,
        args,
        store,
        params={"pipeline": body.pipeline, **record},
        user_id=user.id,
        prepare=prepare,
    )
    return JobStarted(id=int(job.id or 0), status=job.status)


@router.get("", response_model=Page[RunPublic])
def list_runs(
    session: SessionDep,
    user: CurrentUser,
    paging: PagingDep,
    cloud_id: Annotated[QueryId | None, Query()] = None,
    dataset_id: Annotated[QueryId | None, Query()] = None,
    pipeline: Annotated[str | None, Query()] = None,
) -> Page[RunPublic]:
    """Runs, newest first."""
    query = select(Run, Job).join(Job, Job.id == Run.id).order_by(Run.id.desc())  # type: ignore[arg-type,attr-defined]
    for column, value in (
        (Run.cloud_id, cloud_id),
        (Run.dataset_id, dataset_id),
        (Run.pipeline, pipeline),
    ):
        if value is not None:
            query = query.where(column == value)
    rows, total = paging.page(session, query)
    return Page(items=[run_public(r, j) for r, j in rows], total=total)


@router.get("/{run_id:int}", response_model=RunPublic, responses=PATH_ID)
def get_run(run: RunDep, session: SessionDep, user: CurrentUser) -> RunPublic:
    """A run: status, progress in [0, 1], the result JSON when done, the error when failed."""
    job = session.get(Job, run.id)
    assert job is not None
    return run_public(run, job)


@router.get(
    "/{run_id:int}/mcap",
    response_class=FileResponse,
    responses=answers(
        binary_file("the run as an MCAP file"), PATH_ID, conflict("the run has no result yet")
    ),
)
def run_mcap(
    run: RunDep, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> FileResponse:
    """The run as an MCAP file for Foxglove: its clouds and poses, detections, grasp points,
    labels and readings (409 if it has no result yet)."""
    from server.services.export.mcap_run import export_run_mcap

    run_id = int(run.id)
    # A folder of the request's own: the file is sent after the handler returns, then removed.
    tmp = Path(tempfile.mkdtemp(prefix=f"stalkbot-run-{run_id}-"))
    out = tmp / f"run-{run_id}.mcap"
    try:
        export_run_mcap(session, settings.data, run_id, out)
    except StalkbotError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(
        out,
        filename=out.name,
        media_type="application/octet-stream",
        background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True),
    )
