"""``/api/studies``: tuning studies (issue 15) as tune jobs: start one on the store's labelled
clouds, list them, read one (its trials with their scores, the best set, the held-out scores
before and after), and take its best parameters, which ``POST /api/runs`` accepts as ``params``.

A study's id is its job's. While it runs, its trials are read from its Optuna storage; when it
is done, from the job's result (:mod:`server.services.tuning.study`). The request and response
models are here rather than in :mod:`server.api.schemas`: they extend the tuning's own
:class:`~server.services.tuning.space.TuneParams`.
"""

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status
from pydantic import BaseModel, Field
from sqlmodel import Session, select

from pipeline.errors import StalkbotError
from pipeline.registry import PIPELINES, PipelineChoice, with_params
from server.api.deps import CurrentUser, JobsDep, Operator, PagingDep, SessionDep, SettingsDep
from server.api.responses import (
    BODY,
    JOB,
    OPERATOR,
    SIGNED_IN,
    answers,
    conflict,
    invalid,
    not_found,
)
from server.api.schemas import MAX_ID, Id, JobStarted, Page
from server.services.tuning.space import TuneParams, search_space
from server.store.models import Job, JobStatus

router = APIRouter(prefix="/studies", tags=["studies"], responses=SIGNED_IN)

MAX_STUDY_CLOUDS = 1000
"""The most labelled clouds one study may name (its trials: at most
:data:`server.services.tuning.space.MAX_TRIALS`)."""


class StudyRequest(TuneParams, PipelineChoice):
    """A study: the tuning settings, the starting set (``preset``, default the pipeline's, with
    ``params`` over it, as ``POST /api/runs`` takes them) and the labelled clouds to use
    (``cloud_ids``; default: every cloud with accepted labels)."""

    cloud_ids: list[Id] | None = Field(None, max_length=MAX_STUDY_CLOUDS)


StudyCreate = with_params(StudyRequest, "StudyCreate")
"""A study's request: one model per pipeline, told apart by ``pipeline``."""


class StudySummary(BaseModel):
    """A study in a list: its job's state and the headline figures once done."""

    id: int
    status: JobStatus
    progress: float
    message: str
    pipeline: str | None
    metric: str | None
    trials: int | None
    start: str | None
    best_score: float | None
    held_out_before: dict[str, float] | None
    held_out_after: float | None
    error: str | None
    created_at: datetime
    finished_at: datetime | None


class StudyPublic(StudySummary):
    """A study: the summary, its trial log (each trial's number, state, score, searched
    values and the cloud ids it ran on), the search space, the split, the best set."""

    study_name: str | None
    trial_log: list[dict[str, Any]]
    space: list[dict[str, Any]] | None
    train_cloud_ids: list[int] | None
    held_out_cloud_ids: list[int] | None
    best: dict[str, Any] | None
    held_out: dict[str, Any] | None


class StudyBest(BaseModel):
    """The best parameters of a finished study: ``params`` is the full parameter set, to give
    ``POST /api/runs`` as ``params`` (or save as a ``--params`` file)."""

    id: int
    pipeline: str
    score: float
    params: dict[str, Any]


def _summary(job: Job) -> dict[str, Any]:
    p, r = job.params or {}, job.result or {}
    held = r.get("held_out") or {}
    return {
        "id": int(job.id or 0),
        "status": job.status,
        "progress": job.progress,
        "message": job.message,
        "pipeline": p.get("pipeline"),
        "metric": r.get("metric", p.get("metric")),
        "trials": p.get("trials"),
        "start": p.get("start"),
        "best_score": (r.get("best") or {}).get("score"),
        "held_out_before": {k: v["score"] for k, v in held["before"].items()} if held else None,
        "held_out_after": held["after"]["score"] if held else None,
        "error": job.error,
        "created_at": job.created_at,
        "finished_at": job.finished_at,
    }


def _study_job(session: Session, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None or job.kind != "tune":
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"study {job_id} does not exist")
    return job


StudyId = Annotated[int, Path(ge=1, le=MAX_ID)]
STUDY = not_found("no tuning study has the path's id")


def _live_trials(database_url: str, name: str | None) -> list[dict[str, Any]]:
    """The trials so far of a running study, from its Optuna storage (none if it has not
    started or the storage cannot be read just now)."""
    if not name:
        return []
    import optuna

    from server.services.tuning.study import study_storage, trial_log

    try:
        return trial_log(optuna.load_study(study_name=name, storage=study_storage(database_url)))
    except Exception:  # not created yet (KeyError), or the storage busy: nothing to show yet
        return []


@router.post(
    "",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(
        OPERATOR, BODY, JOB, conflict("fewer than 2 of the clouds have accepted labels")
    ),
)
def start_study(
    body: StudyCreate, session: SessionDep, user: Operator, jobs: JobsDep, settings: SettingsDep
) -> JobStarted:
    """Queue a tuning study on the labelled clouds; poll ``GET /api/studies/{id}``."""
    from server.services.tuning.data import labelled_clouds, new_study_name, tune_job

    start = body.model()  # validated once, with the request
    try:
        search_space(start, body.pipeline, body.fields, body.spread)
    except StalkbotError as exc:
        raise invalid(("body", "fields"), str(exc)) from exc
    clouds = labelled_clouds(session, settings.data, body.cloud_ids)
    if len(clouds) < 2:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"a study needs at least 2 clouds with accepted labels; {len(clouds)} found",
        )
    # The request validated these already: taken over, not validated again.
    tune = TuneParams.model_construct(**{k: getattr(body, k) for k in TuneParams.model_fields})
    entry = PIPELINES[body.pipeline]
    start_name = body.preset or entry.default_set
    if start != entry.preset(body.preset):
        start_name += " with overrides"
    name = new_study_name()
    args = (tune, start, start_name, clouds, settings.database(), name)
    record = {**tune.model_dump(mode="json"), "start": start_name, "study_name": name,
              "cloud_ids": [c.id for c in clouds]}  # fmt: skip

    def store(s: Session, job: Job, value: dict[str, Any]) -> dict[str, Any]:
        return value

    job = jobs.submit("tune", tune_job, args, store, params=record, user_id=user.id)
    return JobStarted(id=int(job.id or 0), status=job.status)


@router.get("", response_model=Page[StudySummary])
def list_studies(session: SessionDep, user: CurrentUser, paging: PagingDep) -> Page[StudySummary]:
    """Tuning studies, newest first."""
    query = select(Job).where(Job.kind == "tune").order_by(Job.id.desc())  # type: ignore[union-attr]
    rows, total = paging.page(session, query)
    return Page(items=[StudySummary(**_summary(j)) for j in rows], total=total)


@router.get("/{job_id:int}", response_model=StudyPublic, responses=STUDY)
def get_study(
    job_id: StudyId, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> StudyPublic:
    """A study: its trials and scores, the best set, the held-out scores before and after."""
    job = _study_job(session, job_id)
    r = job.result or {}
    name = (job.params or {}).get("study_name")
    log = r["trial_log"] if "trial_log" in r else _live_trials(settings.database(), name)
    return StudyPublic(
        **_summary(job),
        study_name=name,
        trial_log=log,
        space=r.get("space"),
        train_cloud_ids=r.get("train_cloud_ids"),
        held_out_cloud_ids=r.get("held_out_cloud_ids"),
        best=r.get("best"),
        held_out=r.get("held_out"),
    )


@router.get(
    "/{job_id:int}/best",
    response_model=StudyBest,
    responses=answers(STUDY, conflict("the study has not finished")),
)
def study_best(job_id: StudyId, session: SessionDep, user: CurrentUser) -> StudyBest:
    """The best parameters of a finished study (409 before), to pass to a run as ``params``."""
    job = _study_job(session, job_id)
    if job.status != JobStatus.done or not job.result:
        raise HTTPException(status.HTTP_409_CONFLICT, f"study {job_id} has not finished")
    best = job.result["best"]
    return StudyBest(
        id=job_id, pipeline=job.result["pipeline"], score=best["score"], params=best["params"]
    )
