"""``/api/viewer``: where the 3-D view is (its viser client, started on first use), showing a
finished run in it, and the last point a click picked there."""

from __future__ import annotations

import threading
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict
from sqlmodel import select

from server.deps import CurrentUser, SessionDep, SettingsDep
from server.schemas import Id
from server.store.models import Cloud, Job, JobStatus, Label, LabelStatus

router = APIRouter(prefix="/viewer", tags=["viewer"])
_starting = threading.Lock()


class ViewerUrl(BaseModel):
    url: str


class ShowRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run_id: Id


class ShownPublic(BaseModel):
    run_id: int
    points_shown: int
    nodes: list[str]


class PickPublic(BaseModel):
    client_id: int
    run_id: int
    point: tuple[float, float, float]


def viewer(request: Request, settings: Any) -> Any:
    """The app's viewer, started on first use."""
    with _starting:
        if getattr(request.app.state, "viewer", None) is None:
            from server.viewer import Viewer

            request.app.state.viewer = Viewer("127.0.0.1", settings.viewer_port)
        return request.app.state.viewer


@router.get("", response_model=ViewerUrl)
def where(request: Request, user: CurrentUser, settings: SettingsDep) -> ViewerUrl:
    """The 3-D view's address (viser's client, on 127.0.0.1; the console embeds it)."""
    return ViewerUrl(url=viewer(request, settings).url)


@router.post("/show", response_model=ShownPublic)
def show(
    body: ShowRequest,
    request: Request,
    session: SessionDep,
    user: CurrentUser,
    settings: SettingsDep,
) -> ShownPublic:
    """Show a finished run in the 3-D view: its cloud, stalks, grasp points and the labels of
    its cloud (not the rejected ones)."""
    from pipeline.cloud import read_cloud
    from server.deps import one_or_404
    from server.store.models import Run

    run = one_or_404(session, Run, body.run_id, "run")
    job = session.get(Job, run.id)
    if job is None or job.status != JobStatus.done or not job.result or run.cloud_id is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run.id} has no result to show yet")
    cloud = one_or_404(session, Cloud, run.cloud_id, "cloud")
    points = read_cloud(settings.data / cloud.path)
    labels = session.exec(
        select(Label).where(Label.cloud_id == cloud.id, Label.status != LabelStatus.rejected)
    ).all()
    shown = viewer(request, settings).show(
        int(run.id or 0),
        points.xyz,
        points.rgb,
        job.result,
        [{"id": lb.id, "base": lb.base, "top": lb.top} for lb in labels],
    )
    return ShownPublic(run_id=shown.run_id, points_shown=len(shown.points), nodes=shown.nodes)


@router.get("/pick", response_model=PickPublic)
def last_pick(request: Request, user: CurrentUser) -> PickPublic:
    """The last point a click in the 3-D view picked on the shown cloud (404 if none yet)."""
    v = getattr(request.app.state, "viewer", None)
    picks = [] if v is None else list(v.picks.values())
    if not picks:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no point has been picked in the 3-D view")
    p = picks[-1]
    return PickPublic(client_id=p.client_id, run_id=p.run_id, point=p.point)
