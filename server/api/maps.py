"""``/api/maps``: a row's stalk map from stored datasets, as a job (:mod:`pipeline.stalks.rowmap`).

``POST /api/maps`` names the datasets in order along the row; a worker tracks their stalks
(pipeline B's continuous mode), draws the plot into ``maps/`` under the data directory and
returns the map, which is stored as the job's result (in the database the console reads, in
the transaction that ends the job). The map's JSON, its per-stalk table as CSV and its plot as
PNG are then read by the job's id.
"""

import uuid
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlmodel import Session

from pipeline.stalks.params import PARAMETER_SETS, RowMapParams
from pipeline.stalks.rowmap import RowMap, csv_text
from pipeline.strict import StrictJson
from server.api.deps import (
    CurrentUser,
    JobDep,
    JobsDep,
    Operator,
    SessionDep,
    SettingsDep,
    one_or_404,
)
from server.api.responses import (
    BODY,
    FILE_GONE,
    JOB,
    OPERATOR,
    SIGNED_IN,
    answers,
    binary_file,
    conflict,
    csv_file,
    not_found,
)
from server.api.schemas import Id, JobStarted
from server.services.tasks import row_map_job
from server.store.models import Dataset, Job, JobStatus

router = APIRouter(prefix="/maps", tags=["maps"], responses=SIGNED_IN)

KIND = "map"
MAP = not_found("no job has the path's id, or it is not a row map")
NOT_DONE = conflict("the map has not finished (or failed: the detail says why)")
MAX_MAP_DATASETS = 100
"""Datasets one map may combine: a long row is a few drives, not hundreds."""


class MapParams(RowMapParams):
    """:class:`pipeline.stalks.params.RowMapParams` with the names of pipeline B's sets in its
    schema (its validator still runs)."""

    stalk_set: str | None = Field(
        RowMapParams.model_fields["stalk_set"].default,
        description=RowMapParams.model_fields["stalk_set"].description,
        json_schema_extra={"enum": [*PARAMETER_SETS, None]},
    )


class MapCreate(BaseModel):
    """A row map of stored datasets, given in order along the row; ``params`` as
    :class:`pipeline.stalks.params.RowMapParams` (absent fields: its defaults), whose
    ``track.low_m`` is below its ``track.high_m`` (a 422 naming ``params.track`` otherwise)."""

    model_config = ConfigDict(extra="forbid")

    dataset_ids: list[Id] = Field(
        min_length=1, max_length=MAX_MAP_DATASETS, json_schema_extra={"uniqueItems": True}
    )
    params: Annotated[MapParams, StrictJson()] = Field(default_factory=MapParams)

    @field_validator("dataset_ids")
    @classmethod
    def _once_each(cls, v: list[int]) -> list[int]:
        twice = sorted({i for i in v if v.count(i) > 1})
        if twice:
            raise ValueError(f"dataset {twice[0]} is given more than once")
        return v


class MapPublic(BaseModel):
    """A row map's job: its state, the datasets and parameters, and when done the map (stalks,
    bins of counts per metre, gaps) with its summary."""

    id: int
    status: JobStatus
    progress: float
    message: str
    dataset_ids: list[int]
    params: dict[str, Any]
    summary: dict[str, Any] | None
    map: RowMap | None
    error: str | None
    created_at: datetime
    finished_at: datetime | None


def _map_job(job: Job) -> Job:
    if job.kind != KIND:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job.id} is not a row map")
    return job


def _done(job: Job) -> dict[str, Any]:
    """The result of a finished map job, or a 409 saying what it is instead."""
    _map_job(job)
    if job.status != JobStatus.done or not job.result:
        why = f": {job.error}" if job.error else ""
        raise HTTPException(status.HTTP_409_CONFLICT, f"map {job.id} is {job.status}{why}")
    return job.result


@router.post(
    "",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, BODY, JOB, not_found("a dataset the map names does not exist")),
)
def start_map(
    body: MapCreate, session: SessionDep, user: Operator, jobs: JobsDep, settings: SettingsDep
) -> JobStarted:
    """Queue a row map of the datasets (in order along the row); poll ``GET /api/maps/{id}``."""
    datasets = [one_or_404(session, Dataset, i, "dataset") for i in body.dataset_ids]
    rel = f"maps/{uuid.uuid4().hex}.png"
    (settings.data / "maps").mkdir(parents=True, exist_ok=True)
    ids = list(body.dataset_ids)

    def store(session: Session, job: Job, value: dict[str, Any]) -> dict[str, Any]:
        return {**value, "plot": rel, "dataset_ids": ids}

    job = jobs.submit(
        KIND,
        row_map_job,
        (
            [str(settings.data / d.path) for d in datasets],
            body.params.model_dump(mode="json"),
            str(settings.data / rel),
        ),
        store,
        params={"dataset_ids": ids, "params": body.params.model_dump(mode="json")},
        user_id=user.id,
    )
    return JobStarted(id=int(job.id or 0), status=job.status)


@router.get("/{job_id:int}", response_model=MapPublic, responses=MAP)
def get_map(job: JobDep, user: CurrentUser) -> MapPublic:
    """A row map's state, and when done the map and its summary."""
    _map_job(job)
    asked = job.params or {}
    done = job.result if job.status == JobStatus.done and job.result else None
    return MapPublic(
        id=int(job.id or 0),
        status=job.status,
        progress=job.progress,
        message=job.message,
        dataset_ids=asked.get("dataset_ids", []),
        params=asked.get("params", {}),
        summary=None if done is None else done.get("summary"),
        map=None if done is None else RowMap.model_validate(done["map"]),
        error=job.error,
        created_at=job.created_at,
        finished_at=job.finished_at,
    )


@router.get(
    "/{job_id:int}/plot.png",
    response_class=FileResponse,
    responses=answers(binary_file("the map's plot", "image/png"), MAP, NOT_DONE, FILE_GONE),
)
def map_plot(job: JobDep, user: CurrentUser, settings: SettingsDep) -> FileResponse:
    """The map's plot: stalks along the row by diameter over the counts per metre (PNG)."""
    result = _done(job)
    path = settings.data / str(result.get("plot", ""))
    if not path.is_file() or path.suffix != ".png":
        raise HTTPException(status.HTTP_410_GONE, f"map {job.id}: its plot file is missing")
    return FileResponse(path, media_type="image/png", filename=f"map-{job.id}.png")


@router.get(
    "/{job_id:int}/map.csv",
    response_class=Response,
    responses=answers(csv_file("the map's per-stalk table"), MAP, NOT_DONE),
)
def map_csv(job: JobDep, user: CurrentUser) -> Response:
    """The map's per-stalk table: position along and across the row, diameter, spacing."""
    m = RowMap.model_validate(_done(job)["map"])
    return Response(
        csv_text(m),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="map-{job.id}.csv"'},
    )
