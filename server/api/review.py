"""``/api/review``: a run scored against the accepted labels of its cloud (thesis 6.2, Tables
6.2/6.3), and the Appendix E equivalence test of automated against manual readings."""

from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel
from sqlmodel import select

from pipeline.evaluate import MatchParams, Truth, TruthStalk, evaluate_result
from pipeline.results import DetectionResult
from server.api.deps import CurrentUser, RunDep, SessionDep
from server.api.responses import PATH_ID, SIGNED_IN, answers, conflict
from server.store.models import Cloud, Job, JobStatus, Label, LabelStatus, Reading, ReadingSource

router = APIRouter(prefix="/review", tags=["review"], responses=SIGNED_IN)


class RunReview(BaseModel):
    """Precision, recall and F1 of a run's stalks against its cloud's accepted labels (true
    positives, false positives, false negatives as in thesis Tables 6.2/6.3), which labels and
    detections matched, and the grasp points' correctness when the run has them."""

    run_id: int
    cloud_id: int
    labels: int
    detections: int
    stalks: dict[str, Any]
    grasp_points: dict[str, Any] | None


def _up(cloud: Cloud | None) -> tuple[float, float, float]:
    """The vertical in the cloud's frame: from its pose (dataset clouds), else +z."""
    if cloud is not None and cloud.pose is not None:
        up = np.asarray(cloud.pose)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        return (float(up[0]), float(up[1]), float(up[2]))
    return (0.0, 0.0, 1.0)


@router.get(
    "/runs/{run_id:int}",
    response_model=RunReview,
    responses=answers(
        PATH_ID, conflict("the run has not finished, or its cloud has no accepted labels")
    ),
)
def review_run(run: RunDep, session: SessionDep, user: CurrentUser) -> RunReview:
    """Score a finished run against the accepted labels of its cloud."""
    job = session.get(Job, run.id)
    if job is None or job.status != JobStatus.done or run.cloud_id is None or job.result is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run.id} has not finished")
    labels = session.exec(
        select(Label).where(Label.cloud_id == run.cloud_id, Label.status == LabelStatus.accepted)
    ).all()
    if not labels:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"cloud {run.cloud_id} has no accepted labels to score run {run.id} against",
        )
    up = _up(session.get(Cloud, run.cloud_id))
    truth = Truth(
        frame=f"cloud {run.cloud_id}",
        up=up,
        min_visible_points=0,
        stalks=[
            TruthStalk(
                id=int(lb.id or 0),
                base=tuple(lb.base),
                top=tuple(lb.top),  # type: ignore[arg-type]
                radius=lb.radius_m,
            )
            for lb in labels
        ],
    )
    result = DetectionResult.model_validate(job.result)
    scored = evaluate_result(result.stalks, result.grasp_points, truth, MatchParams())
    return RunReview(
        run_id=run.id,
        cloud_id=run.cloud_id,
        labels=len(labels),
        detections=len(result.stalks),
        stalks=scored["stalks"],
        grasp_points=scored.get("grasp_points"),
    )


class PenetrometerReview(BaseModel):
    """Appendix E on the stored readings: per stalk (label, or plot when a reading has no
    label) one automated reading (the mean of its automated ones) against its manual ones;
    the two one-sided tests at the margin and confidence of :class:`TostParams`."""

    stalks: int
    automated: int
    manual: int
    mean_manual_n: float
    differences_n: list[float]
    """Per stalk, its automated reading minus the mean of its manual ones (thesis Figure 4.9)."""
    result: dict[str, Any]
    equivalent: bool


@router.get(
    "/penetrometer",
    response_model=PenetrometerReview,
    responses=conflict("too few stalks have both automated and manual readings"),
)
def review_penetrometer(session: SessionDep, user: CurrentUser) -> PenetrometerReview:
    """Are the automated readings equivalent to the manual ones (TOST, Appendix E)?"""
    from hardware.equivalence import compare_readings

    auto: dict[tuple[str, int], list[float]] = {}
    manual: dict[tuple[str, int], list[float]] = {}
    for r in session.exec(select(Reading).where(Reading.force_n.is_not(None))).all():  # type: ignore[union-attr]
        key = ("label", r.label_id) if r.label_id is not None else ("plot", int(r.plot_id or 0))
        (auto if r.source == ReadingSource.automated else manual).setdefault(key, []).append(
            float(r.force_n or 0.0)
        )
    both = sorted(set(auto) & set(manual))
    if len(both) < 2 or sum(len(manual[k]) for k in both) < 3:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the test needs stalks with both automated and manual readings; {len(both)} have "
            "both (at least 2 stalks and 3 manual readings)",
        )
    test = compare_readings([float(np.mean(auto[k])) for k in both], [manual[k] for k in both])
    m = [v for k in both for v in manual[k]]
    return PenetrometerReview(
        stalks=len(both),
        automated=sum(len(auto[k]) for k in both),
        manual=len(m),
        mean_manual_n=float(np.mean(m)),
        differences_n=[float(np.mean(auto[k]) - np.mean(manual[k])) for k in both],
        result=test.model_dump(),
        equivalent=test.equivalent,
    )
