"""``/api/jobs``: every kind of job (runs, twins, captures, routines), its state, cancelling."""

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status
from sqlmodel import select

from server.api.deps import CurrentUser, JobDep, JobsDep, Operator, PagingDep, SessionDep
from server.api.responses import BODY, OPERATOR, PATH_ID, SIGNED_IN, answers, conflict
from server.api.schemas import JobPublic, JobStarted, Page
from server.store.models import Job, JobStatus

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=SIGNED_IN)


@router.get("", response_model=Page[JobPublic])
def list_jobs(
    session: SessionDep,
    user: CurrentUser,
    paging: PagingDep,
    kind: Annotated[str | None, Query(description="only jobs of this kind")] = None,
    job_status: Annotated[JobStatus | None, Query(alias="status")] = None,
) -> Page[JobPublic]:
    """Jobs, newest first."""
    query = select(Job).order_by(Job.id.desc())  # type: ignore[union-attr]
    if kind is not None:
        query = query.where(Job.kind == kind)
    if job_status is not None:
        query = query.where(Job.status == job_status)
    rows, total = paging.page(session, query)
    return Page(items=[JobPublic.model_validate(j) for j in rows], total=total)


@router.get("/{job_id:int}", response_model=JobPublic, responses=PATH_ID)
def get_job(job: JobDep, user: CurrentUser) -> JobPublic:
    """A job's kind, status, progress in [0, 1], result when done, error when failed."""
    return JobPublic.model_validate(job)


@router.post(
    "/{job_id:int}/cancel",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(
        OPERATOR, PATH_ID, BODY, conflict("the job has ended, or runs in another server process")
    ),
)
def cancel_job(job: JobDep, user: Operator, jobs: JobsDep) -> JobStarted:
    """Ask a queued or running job to stop; it ends as ``cancelled`` at its next check."""
    if job.status not in (JobStatus.queued, JobStatus.running):
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job.id} is already {job.status}")
    if not jobs.cancel(int(job.id or 0)):
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job.id} is not running here")
    return JobStarted(id=int(job.id or 0), status=job.status)
