"""``/api/viewer``: where the 3-D view is (its viser client, started on first use), showing a
finished run in it, and the last point a click picked there."""

from __future__ import annotations

import threading
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, model_validator
from sqlmodel import select

from server.deps import CurrentUser, SessionDep, SettingsDep, one_or_404
from server.schemas import Id
from server.store.models import Cloud, Job, JobStatus, Label, LabelStatus, Run

router = APIRouter(prefix="/viewer", tags=["viewer"])
_starting = threading.Lock()


class ViewerUrl(BaseModel):
    url: str


class ShowRequest(BaseModel):
    """A finished run (its cloud with its detections) or a cloud alone, with its labels."""

    model_config = ConfigDict(extra="forbid")

    run_id: Id | None = None
    cloud_id: Id | None = None

    @model_validator(mode="after")
    def _one(self) -> ShowRequest:
        if (self.run_id is None) == (self.cloud_id is None):
            raise ValueError("give one of run_id and cloud_id")
        return self


class ShownPublic(BaseModel):
    cloud_id: int
    run_id: int | None
    points_shown: int
    nodes: list[str]


class PickPublic(BaseModel):
    client_id: int
    run_id: int | None
    point: tuple[float, float, float]


def viewer(request: Request, settings: Any) -> Any:
    """The app's viewer, started on first use."""
    with _starting:
        if getattr(request.app.state, "viewer", None) is None:
            from server.viewer import Viewer

            request.app.state.viewer = Viewer(
                "127.0.0.1", settings.viewer_port, max_points=settings.viewer_max_points
            )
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
    """Show a finished run (its cloud, stalks and grasp points) or a cloud in the 3-D view,
    with the cloud's labels (not the rejected ones); the cloud shown already is not resent."""
    from pipeline.cloud import read_cloud

    result: dict[str, Any] = {}
    run = None
    if body.run_id is not None:
        run = one_or_404(session, Run, body.run_id, "run")
        job = session.get(Job, run.id)
        if job is None or job.status != JobStatus.done or not job.result or run.cloud_id is None:
            raise HTTPException(status.HTTP_409_CONFLICT, f"run {run.id} has no result to show")
        result = job.result
    cloud = one_or_404(session, Cloud, run.cloud_id if run else body.cloud_id or 0, "cloud")
    labels = session.exec(
        select(Label).where(Label.cloud_id == cloud.id, Label.status != LabelStatus.rejected)
    ).all()
    v = viewer(request, settings)
    key = f"{cloud.id}:{cloud.sha256}"
    run_id = None if run is None else int(run.id or 0)
    overlays = [{"id": lb.id, "base": lb.base, "top": lb.top} for lb in labels]
    try:  # the cloud shown already: only what is on it is sent
        if v.shown is None or v.shown.cloud_key != key:
            raise ValueError("another cloud is shown")
        shown = v.show(key, run_id, None, None, result, overlays)
    except ValueError:
        points = read_cloud(settings.data / cloud.path)
        shown = v.show(key, run_id, points.xyz, points.rgb, result, overlays)
    return ShownPublic(
        cloud_id=int(cloud.id or 0),
        run_id=shown.run_id,
        points_shown=len(shown.points),
        nodes=shown.nodes,
    )


@router.get("/pick", response_model=PickPublic)
def last_pick(request: Request, user: CurrentUser) -> PickPublic:
    """The last point a click in the 3-D view picked on the shown cloud (404 if none yet)."""
    v = getattr(request.app.state, "viewer", None)
    picks = [] if v is None else list(v.picks.values())
    if not picks:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no point has been picked in the 3-D view")
    p = picks[-1]
    return PickPublic(client_id=p.client_id, run_id=p.run_id, point=p.point)
