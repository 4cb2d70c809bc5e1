"""``/api/batches``: one pipeline over many stored datasets, as a job (``stalkbot batch``'s
runner, :mod:`server.services.batch.runner`).

``POST`` checks the parameters and that every dataset exists at once (a bad one is a 4xx,
nothing is queued), makes the batch's row and queues the batch as a job of kind ``batch`` on a
thread of the server (its engine's workers do the pipelines: a process pool of its own, or
Ray); its progress and time left are the job's. Runs already in the store with the same key
are skipped, so a batch posted again after an interruption does only what is left. Batches
run one at a time: each has the machine's cores (or a Ray's) to itself.
"""

from __future__ import annotations

import threading
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Path, status
from pydantic import BaseModel, ConfigDict, Field
from sqlmodel import Session, select

from pipeline.errors import Cancelled
from pipeline.progress import CancelToken, ProgressCallback
from pipeline.registry import PipelineChoice, with_params
from server.api.deps import CurrentUser, JobsDep, Operator, PagingDep, SessionDep, SettingsDep
from server.api.responses import (
    BODY,
    JOB,
    OPERATOR,
    PATH_ID,
    SIGNED_IN,
    answers,
    invalid,
    not_found,
)
from server.api.schemas import MAX_ID, Id, Integer, Page
from server.services.batch.engines import EngineParams, error_text
from server.store.models import Batch, BatchItem, Dataset, Job, JobStatus

router = APIRouter(prefix="/batches", tags=["batches"], responses=SIGNED_IN)

MAX_BATCH_DATASETS = 500
"""The most datasets one batch may name."""
MAX_API_WORKERS = 16
"""The most worker processes (or Ray tasks at once) one batch may ask for."""

_one_at_a_time = threading.Lock()

ADDRESS_FOR_RAY = [
    {"required": ["engine"], "properties": {"engine": {"const": "ray"}}},
    {"properties": {"address": {"anyOf": [{"type": "null"}, {"const": ""}]}}},
]
"""The batch's rule in JSON Schema: the ray engine, or no address."""


class BatchRequest(PipelineChoice):
    """A batch over stored datasets; ``params`` over the pipeline's set (``preset``);
    ``address`` is for the ray engine only."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"anyOf": ADDRESS_FOR_RAY})

    dataset_ids: list[Id] = Field(min_length=1, max_length=MAX_BATCH_DATASETS)
    engine: Literal["local", "ray"] = EngineParams.model_fields["engine"].default
    workers: Integer = Field(EngineParams.model_fields["workers"].default, ge=1, le=MAX_API_WORKERS)
    address: str | None = Field(None, max_length=200, description="Ray cluster host:port")


BatchCreate = with_params(BatchRequest, "BatchCreate")
"""A batch's request: one model per pipeline, told apart by ``pipeline``."""


class BatchStarted(BaseModel):
    """The batch's job was queued: poll ``GET /api/jobs/{id}`` or ``/api/batches/{batch_id}``."""

    id: int
    status: JobStatus
    batch_id: int


class BatchItemPublic(BaseModel):
    """One dataset of a batch: done (its run), skipped (found in the store), failed (why)."""

    model_config = ConfigDict(from_attributes=True)

    position: int
    name: str
    dataset_id: int | None
    run_id: int | None
    status: str
    error: str | None
    seconds: float | None
    score: dict[str, Any] | None


class BatchPublic(BaseModel):
    """A batch, its job's progress, and its summary once it ended."""

    id: int
    job_id: int | None
    pipeline: str
    params: dict[str, Any] | None
    engine: str
    workers: int
    status: str
    progress: float | None
    message: str | None
    error: str | None
    summary: dict[str, Any] | None
    created_at: datetime
    finished_at: datetime | None


class BatchDetail(BatchPublic):
    items: list[BatchItemPublic]


def _public(batch: Batch, job: Job | None) -> BatchPublic:
    state = batch.status
    if job is not None and state == "running" and job.status != JobStatus.running:
        state = job.status.value  # queued; or failed (e.g. the server stopped mid-batch)
    return BatchPublic(
        id=int(batch.id or 0),
        job_id=batch.job_id,
        pipeline=batch.pipeline,
        params=batch.params,
        engine=batch.engine,
        workers=batch.workers,
        status=state,
        progress=None if job is None else job.progress,
        message=None if job is None else job.message,
        error=None if job is None else job.error,
        summary=batch.summary,
        created_at=batch.created_at,
        finished_at=batch.finished_at,
    )


@router.post(
    "",
    response_model=BatchStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, BODY, JOB, not_found("a dataset the batch names does not exist")),
)
def start_batch(
    body: BatchCreate, session: SessionDep, user: Operator, jobs: JobsDep, settings: SettingsDep
) -> BatchStarted:
    """Queue a batch; poll ``GET /api/batches/{batch_id}`` (or the job)."""
    from server.services.batch.runner import BatchInput, BatchSpec, mark_ended, run_batch

    if body.address and body.engine != "ray":
        raise invalid(("body", "address"), "address is for the ray engine")
    # within BatchCreate's bounds, which are inside the engine's own
    engine = EngineParams(engine=body.engine, workers=body.workers, address=body.address)
    found = session.exec(select(Dataset.id).where(Dataset.id.in_(body.dataset_ids))).all()  # type: ignore[union-attr]
    missing = sorted(set(body.dataset_ids) - set(found))
    if missing:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"dataset {', '.join(map(str, missing))} does not exist"
        )
    spec = BatchSpec(pipeline=body.pipeline, preset=body.preset, params=body.model(),
                     engine=engine)  # fmt: skip
    inputs = [BatchInput(name=f"dataset {i}", dataset_id=i) for i in body.dataset_ids]
    made: dict[str, int] = {}

    def prepare(s: Session, job: Job) -> None:
        batch = Batch(pipeline=body.pipeline, engine=body.engine, workers=body.workers,
                      job_id=job.id, user_id=user.id)  # fmt: skip
        s.add(batch)
        s.flush()
        made["batch"], made["job"] = int(batch.id or 0), int(job.id or 0)

    def work(*, progress: ProgressCallback, cancel: CancelToken) -> dict[str, Any]:
        progress(0.0, "waiting for the batch before")
        with _one_at_a_time:
            try:
                summary = run_batch(jobs.engine, settings.data, inputs, spec, user_id=user.id,
                                    job_id=made["job"], progress=progress, cancel=cancel,
                                    batch_id=made["batch"])  # fmt: skip
            except BaseException as exc:  # e.g. a Ray address that did not answer
                mark_ended(jobs.engine, made["batch"], "failed", error_text(exc))
                raise
        if summary["status"] == "cancelled":
            raise Cancelled("batch cancelled")
        return summary

    def store(s: Session, job: Job, summary: dict[str, Any]) -> dict[str, Any]:
        return summary

    job = jobs.submit(
        "batch",
        work,
        (),
        store,
        where="thread",
        params=spec.model_dump(mode="json"),
        user_id=user.id,
        prepare=prepare,
    )
    return BatchStarted(id=int(job.id or 0), status=job.status, batch_id=made["batch"])


@router.get("", response_model=Page[BatchPublic])
def list_batches(session: SessionDep, user: CurrentUser, paging: PagingDep) -> Page[BatchPublic]:
    """Batches, newest first."""
    query = select(Batch).order_by(Batch.id.desc())  # type: ignore[union-attr]
    rows, total = paging.page(session, query)
    jobs = {
        j.id: j
        for j in session.exec(select(Job).where(Job.id.in_([b.job_id for b in rows]))).all()  # type: ignore[union-attr]
    }
    return Page(items=[_public(b, jobs.get(b.job_id)) for b in rows], total=total)


@router.get("/{batch_id:int}", response_model=BatchDetail, responses=PATH_ID)
def get_batch(
    batch_id: Annotated[int, Path(ge=1, le=MAX_ID)], session: SessionDep, user: CurrentUser
) -> BatchDetail:
    """A batch: its progress, summary and one item per dataset (its run, score or error)."""
    batch = session.get(Batch, batch_id)
    if batch is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"batch {batch_id} does not exist")
    job = None if batch.job_id is None else session.get(Job, batch.job_id)
    items = session.exec(
        select(BatchItem).where(BatchItem.batch_id == batch_id).order_by(BatchItem.position)  # type: ignore[arg-type]
    ).all()
    base = _public(batch, job).model_dump()
    return BatchDetail(**base, items=[BatchItemPublic.model_validate(i) for i in items])
