"""``/api/plots``: breeding plots (row, plot, accession), what readings and labels file under."""

from fastapi import APIRouter, HTTPException, status
from sqlmodel import select

from server.api.deps import CurrentUser, Labeller, PagingDep, PlotDep, SessionDep
from server.api.responses import BODY, LABELLER, PATH_ID, SIGNED_IN, answers, conflict
from server.api.schemas import Page, PlotCreate, PlotPublic
from server.store.models import Plot

router = APIRouter(prefix="/plots", tags=["plots"], responses=SIGNED_IN)


@router.get("", response_model=Page[PlotPublic])
def list_plots(session: SessionDep, user: CurrentUser, paging: PagingDep) -> Page[PlotPublic]:
    rows, total = paging.page(session, select(Plot).order_by(Plot.row, Plot.plot))  # type: ignore[arg-type]
    return Page(items=[PlotPublic.model_validate(p) for p in rows], total=total)


@router.post(
    "",
    response_model=PlotPublic,
    status_code=status.HTTP_201_CREATED,
    responses=answers(LABELLER, BODY, conflict("the row and plot are a plot already")),
)
def create_plot(body: PlotCreate, session: SessionDep, user: Labeller) -> PlotPublic:
    """Add a plot; a row and plot already known is a 409 naming the existing plot."""
    existing = session.exec(
        select(Plot).where(Plot.row == body.row, Plot.plot == body.plot)
    ).first()
    if existing is not None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"row {body.row!r} plot {body.plot!r} is plot {existing.id} already",
        )
    plot = Plot(**body.model_dump())
    session.add(plot)
    session.commit()
    session.refresh(plot)
    return PlotPublic.model_validate(plot)


@router.get("/{plot_id:int}", response_model=PlotPublic, responses=PATH_ID)
def get_plot(plot: PlotDep, user: CurrentUser) -> PlotPublic:
    return PlotPublic.model_validate(plot)
