"""``/api/readings``: penetrometer readings (automated with their force trace, or manual) of a
labelled stalk or a plot; CSV import of manual readings with a report, and CSV export.

A POST with a ``request_id`` already stored answers the stored reading (200) instead of storing
a second one, so a client may retry after a dropped connection.
"""

import csv
import io
from datetime import UTC
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response, UploadFile, status
from pydantic import BaseModel, ValidationError
from sqlmodel import Session, select

from pipeline.results import first_validation_error
from server.api.deps import CurrentUser, Labeller, PagingDep, ReadingDep, SessionDep, one_or_404
from server.api.responses import (
    BODY,
    LABELLER,
    PATH_ID,
    SIGNED_IN,
    answers,
    csv_file,
    invalid,
    not_found,
)
from server.api.schemas import Page, QueryId, ReadingCreate, ReadingDetail, ReadingPublic
from server.store.models import Label, Plot, Reading, ReadingSource, User, utcnow

router = APIRouter(prefix="/readings", tags=["readings"], responses=SIGNED_IN)

CSV_COLUMNS = (
    "label_id",
    "plot_id",
    "row",
    "plot",
    "force_n",
    "diameter_m",
    "diameter_mm",
    "taken_by",
    "taken_at",
    "notes",
    "request_id",
)


def _check_links(session: Session, body: ReadingCreate) -> None:
    if body.label_id is not None:
        one_or_404(session, Label, body.label_id, "label")
    if body.plot_id is not None:
        one_or_404(session, Plot, body.plot_id, "plot")


def _reading(body: ReadingCreate, user: User) -> Reading:
    values = body.model_dump(exclude={"taken_by", "taken_at"})
    return Reading(
        **values,
        taken_by=body.taken_by or user.name,
        taken_at=(body.taken_at or utcnow()).astimezone(UTC),  # as the database gives it back
        user_id=user.id,
    )


def _existing(session: Session, request_id: str | None) -> Reading | None:
    if request_id is None:
        return None
    return session.exec(select(Reading).where(Reading.request_id == request_id)).first()


@router.post(
    "",
    response_model=ReadingPublic,
    status_code=status.HTTP_201_CREATED,
    responses=answers(
        {200: {"model": ReadingPublic, "description": "the reading stored with this request_id"}},
        LABELLER,
        BODY,
        not_found("the label or the plot named does not exist"),
    ),
)
async def create_reading(
    body: ReadingCreate, response: Response, request: Request, user: Labeller
) -> ReadingPublic:
    """Store a reading; with a known ``request_id``, answer the stored one (200). Readings
    POSTed at once are committed together (:mod:`server.store.writer`)."""
    reading, created = await request.app.state.readings.store(_reading(body, user))
    if not created:
        response.status_code = status.HTTP_200_OK
    return ReadingPublic.model_validate(reading)


@router.get("", response_model=Page[ReadingPublic])
def list_readings(
    session: SessionDep,
    user: CurrentUser,
    paging: PagingDep,
    label_id: Annotated[QueryId | None, Query()] = None,
    plot_id: Annotated[QueryId | None, Query()] = None,
    source: Annotated[ReadingSource | None, Query()] = None,
) -> Page[ReadingPublic]:
    """Readings, oldest first."""
    query = select(Reading).order_by(Reading.id)  # type: ignore[arg-type]
    for column, value in (
        (Reading.label_id, label_id),
        (Reading.plot_id, plot_id),
        (Reading.source, source),
    ):
        if value is not None:
            query = query.where(column == value)
    rows, total = paging.page(session, query)
    return Page(items=[ReadingPublic.model_validate(r) for r in rows], total=total)


class ImportReport(BaseModel):
    """What an import took (the new readings' ids) and refused (line, reason)."""

    taken: int
    ids: list[int]
    refused: list[dict[str, Any]]


def _row_to_body(session: Session, row: dict[str, str]) -> ReadingCreate:
    values: dict[str, Any] = {k: v.strip() for k, v in row.items() if k in CSV_COLUMNS and v}
    if "row" in values or "plot" in values:
        plot = session.exec(
            select(Plot).where(
                Plot.row == values.pop("row", ""), Plot.plot == values.pop("plot", "")
            )
        ).first()
        if plot is None:
            raise ValueError(f"no plot with row {row.get('row')!r} and plot {row.get('plot')!r}")
        values["plot_id"] = str(plot.id)
    if "diameter_mm" in values:
        values["diameter_m"] = str(float(values.pop("diameter_mm")) / 1000.0)
    # a CSV's values are text: read as a query's are (a body's JSON is read strictly)
    return ReadingCreate.model_validate_strings({**values, "source": ReadingSource.manual.value})


@router.post("/import", response_model=ImportReport, responses=answers(LABELLER, BODY))
def import_readings(file: UploadFile, session: SessionDep, user: Labeller) -> ImportReport:
    """Manual readings from a CSV with a header: ``plot_id`` (or ``row`` and ``plot``, or
    ``label_id``), ``force_n``, ``diameter_m`` (or ``diameter_mm``), and optionally
    ``taken_by``, ``taken_at`` (ISO 8601 with a zone), ``notes``, ``request_id``. Good rows are
    stored together; each refused row is reported with its line and reason."""
    try:
        text = file.file.read().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise invalid(("body", "file"), f"{file.filename}: not UTF-8 text ({exc})") from exc
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None or not set(reader.fieldnames) & {
        "force_n",
        "diameter_m",
        "diameter_mm",
    }:
        raise invalid(
            ("body", "file"),
            f"{file.filename}: expected a CSV header with force_n and diameter_m "
            f"(known columns: {', '.join(CSV_COLUMNS)})",
        )
    refused: list[dict[str, Any]] = []
    new: list[Reading] = []
    seen: set[str] = set()
    for line, row in enumerate(reader, start=2):
        try:
            body = _row_to_body(session, row)
            _check_links(session, body)
            if body.request_id is not None and (
                body.request_id in seen or _existing(session, body.request_id)
            ):
                raise ValueError(f"request_id {body.request_id!r} is stored already")
        except ValidationError as exc:
            refused.append({"line": line, "reason": first_validation_error(exc)})
            continue
        except (ValueError, HTTPException) as exc:
            reason = exc.detail if isinstance(exc, HTTPException) else str(exc)
            refused.append({"line": line, "reason": reason})
            continue
        if body.request_id is not None:
            seen.add(body.request_id)
        new.append(_reading(body, user))
    session.add_all(new)
    session.commit()
    return ImportReport(taken=len(new), ids=[int(r.id or 0) for r in new], refused=refused)


@router.get("/export.csv", response_class=Response, responses=csv_file("every reading"))
def export_readings(session: SessionDep, user: CurrentUser) -> Response:
    """Every reading as CSV (force in N, diameter in m, times in UTC)."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(
        [
            "id",
            "source",
            "label_id",
            "plot_id",
            "row",
            "plot",
            "accession",
            "force_n",
            "diameter_m",
            "outcome",
            "taken_by",
            "taken_at",
            "notes",
        ]
    )
    plots = {p.id: p for p in session.exec(select(Plot)).all()}
    for r in session.exec(select(Reading).order_by(Reading.id)).all():  # type: ignore[arg-type]
        plot = plots.get(r.plot_id)
        w.writerow(
            [
                r.id,
                r.source,
                r.label_id,
                r.plot_id,
                plot and plot.row,
                plot and plot.plot,
                plot and plot.accession,
                r.force_n,
                r.diameter_m,
                r.outcome,
                r.taken_by,
                r.taken_at.isoformat(),
                r.notes,
            ]
        )
    return Response(
        out.getvalue(),
        media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="readings.csv"'},
    )


@router.get("/{reading_id:int}", response_model=ReadingDetail, responses=PATH_ID)
def get_reading(reading: ReadingDep, user: CurrentUser) -> ReadingDetail:
    """A reading with its force trace (N against s), when it has one."""
    return ReadingDetail.model_validate(reading)
