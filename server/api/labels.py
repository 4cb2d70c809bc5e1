"""``/api/labels``: true stalks marked in a cloud (by a labeller, or a detection accepted as
one), their review status, and their CSV export."""

import csv
import io
import math
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.responses import Response
from sqlmodel import Session, func, select

from server.api.deps import (
    CurrentUser,
    LabelDep,
    Labeller,
    PagingDep,
    RunDep,
    SessionDep,
    one_or_404,
)
from server.api.responses import (
    BODY,
    LABELLER,
    PATH_ID,
    SIGNED_IN,
    answers,
    conflict,
    csv_file,
    invalid,
    not_found,
)
from server.api.schemas import (
    MAX_ID,
    TYPICAL_RADIUS_M,
    LabelCreate,
    LabelPublic,
    LabelUpdate,
    Page,
    QueryId,
)
from server.store.models import (
    Cloud,
    Detection,
    Job,
    JobStatus,
    Label,
    LabelStatus,
    Plot,
    Reading,
    Run,
    User,
    utcnow,
)

router = APIRouter(tags=["labels"], responses=SIGNED_IN)


def label_public(session: Session, label: Label) -> LabelPublic:
    author = None if label.author_id is None else session.get(User, label.author_id)
    return LabelPublic(
        id=int(label.id or 0),
        cloud_id=label.cloud_id,
        base=tuple(label.base),  # type: ignore[arg-type]
        top=tuple(label.top),
        radius=label.radius_m,
        status=label.status,  # type: ignore[arg-type]
        plot_id=label.plot_id,
        detection_id=label.detection_id,
        author=None if author is None else author.name,
        created_at=label.created_at,
        updated_at=label.updated_at,
    )


def _check_axis(base: tuple[float, ...], top: tuple[float, ...]) -> None:
    if math.dist(base, top) < 1e-4:  # not a sum of squares: 1e200 squared overflows
        raise invalid(("body", "top"), "base and top must be different points (0.1 mm apart)")


@router.get("/labels", response_model=Page[LabelPublic])
def list_labels(
    session: SessionDep,
    user: CurrentUser,
    paging: PagingDep,
    cloud_id: Annotated[QueryId | None, Query()] = None,
    plot_id: Annotated[QueryId | None, Query()] = None,
    label_status: Annotated[LabelStatus | None, Query(alias="status")] = None,
) -> Page[LabelPublic]:
    """Labels, oldest first."""
    query = select(Label).order_by(Label.id)  # type: ignore[arg-type]
    for column, value in (
        (Label.cloud_id, cloud_id),
        (Label.plot_id, plot_id),
        (Label.status, label_status),
    ):
        if value is not None:
            query = query.where(column == value)
    rows, total = paging.page(session, query)
    return Page(items=[label_public(session, r) for r in rows], total=total)


@router.post(
    "/labels",
    response_model=LabelPublic,
    status_code=status.HTTP_201_CREATED,
    responses=answers(LABELLER, BODY, not_found("the cloud or the plot named does not exist")),
)
def create_label(body: LabelCreate, session: SessionDep, user: Labeller) -> LabelPublic:
    """Mark a true stalk in a cloud (metres, the cloud's frame)."""
    one_or_404(session, Cloud, body.cloud_id, "cloud")
    if body.plot_id is not None:
        one_or_404(session, Plot, body.plot_id, "plot")
    _check_axis(body.base, body.top)
    label = Label(
        cloud_id=body.cloud_id,
        base=list(body.base),
        top=list(body.top),
        radius_m=body.radius,
        status=body.status,
        plot_id=body.plot_id,
        author_id=user.id,
    )
    session.add(label)
    session.commit()
    session.refresh(label)
    return label_public(session, label)


@router.get("/labels/export.csv", response_class=Response, responses=csv_file("every label"))
def export_labels(session: SessionDep, user: CurrentUser) -> Response:
    """Every label as CSV (metres, each in its cloud's frame)."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(
        [
            "id",
            "cloud_id",
            "base_x_m",
            "base_y_m",
            "base_z_m",
            "top_x_m",
            "top_y_m",
            "top_z_m",
            "radius_m",
            "status",
            "plot_id",
            "detection_id",
            "author",
            "updated_at",
        ]
    )
    for label in session.exec(select(Label).order_by(Label.id)).all():  # type: ignore[arg-type]
        p = label_public(session, label)
        w.writerow(
            [
                p.id,
                p.cloud_id,
                *p.base,
                *p.top,
                p.radius,
                p.status.value,
                p.plot_id,
                p.detection_id,
                p.author,
                p.updated_at.isoformat(),
            ]
        )
    return Response(
        out.getvalue(),
        media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="labels.csv"'},
    )


@router.get("/labels/{label_id:int}", response_model=LabelPublic, responses=PATH_ID)
def get_label(label: LabelDep, session: SessionDep, user: CurrentUser) -> LabelPublic:
    return label_public(session, label)


@router.patch(
    "/labels/{label_id:int}",
    response_model=LabelPublic,
    responses=answers(LABELLER, BODY, not_found("the label, or the plot named, does not exist")),
)
def update_label(
    label: LabelDep, body: LabelUpdate, session: SessionDep, user: Labeller
) -> LabelPublic:
    """Move a label's ends, change its radius, review it (accept or reject), or file it
    under a plot."""
    changes = body.model_dump(exclude_unset=True)
    if "plot_id" in changes and changes["plot_id"] is not None:
        one_or_404(session, Plot, changes["plot_id"], "plot")
    base = changes.get("base") or tuple(label.base)
    top = changes.get("top") or tuple(label.top)
    _check_axis(base, top)
    for key, value in changes.items():
        if value is None and key != "plot_id":
            continue
        column = {"radius": "radius_m"}.get(key, key)
        setattr(label, column, list(value) if key in ("base", "top") else value)
    label.updated_at = utcnow()
    session.add(label)
    session.commit()
    session.refresh(label)
    return label_public(session, label)


@router.delete(
    "/labels/{label_id:int}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=answers(LABELLER, PATH_ID, conflict("readings belong to the label")),
)
def delete_label(label: LabelDep, session: SessionDep, user: Labeller) -> None:
    """Delete a label; refused while readings belong to it (they would lose their stalk)."""
    readings = session.exec(select(func.count()).where(Reading.label_id == label.id)).one()
    if readings:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"label {label.id} has {readings} reading(s); reject it instead, or move them first",
        )
    session.delete(label)
    session.commit()


def _review_detection(
    run: Run, k: int, session: Session, user: User, status_: LabelStatus
) -> LabelPublic:
    """Detection ``k`` of a finished run as a label of the run's cloud with ``status_``."""
    job = session.get(Job, run.id)
    if job is None or job.status != JobStatus.done or run.cloud_id is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run.id} has no result to review yet")
    detection = session.exec(
        select(Detection).where(Detection.run_id == run.id, Detection.k == k)
    ).first()
    if detection is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"run {run.id} has no stalk {k}")
    one_or_404(session, Cloud, run.cloud_id, "cloud")
    label = Label(
        cloud_id=run.cloud_id,
        base=detection.base,
        top=detection.top,
        radius_m=detection.radius_m or TYPICAL_RADIUS_M,
        status=status_,
        detection_id=detection.id,
        author_id=user.id,
    )
    session.add(label)
    session.commit()
    session.refresh(label)
    return label_public(session, label)


REVIEW = answers(
    LABELLER,
    BODY,
    not_found("the run, its stalk k, or its cloud does not exist"),
    conflict("the run has no result to review yet"),
)

DetectionIndex = Annotated[
    int, Path(ge=0, le=MAX_ID, description="the stalk's index in the result")
]


@router.post(
    "/runs/{run_id:int}/detections/{k:int}/accept",
    response_model=LabelPublic,
    status_code=status.HTTP_201_CREATED,
    tags=["runs"],
    responses=REVIEW,
)
def accept_detection(
    run: RunDep, k: DetectionIndex, session: SessionDep, user: Labeller
) -> LabelPublic:
    """Make stalk ``k`` of a finished run an accepted label of the run's cloud."""
    return _review_detection(run, k, session, user, LabelStatus.accepted)


@router.post(
    "/runs/{run_id:int}/detections/{k:int}/reject",
    response_model=LabelPublic,
    status_code=status.HTTP_201_CREATED,
    tags=["runs"],
    responses=REVIEW,
)
def reject_detection(
    run: RunDep, k: DetectionIndex, session: SessionDep, user: Labeller
) -> LabelPublic:
    """Record stalk ``k`` of a finished run as not a stalk: a rejected label of its cloud (a
    reviewed false positive, left out of the review's truth)."""
    return _review_detection(run, k, session, user, LabelStatus.rejected)
