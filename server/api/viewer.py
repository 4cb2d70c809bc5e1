"""``/api/viewer``: where the 3-D view is (its viser client, started on first use), showing a
finished run in it, and the last point a click picked there."""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, model_validator
from sqlmodel import select

from server.api.deps import CurrentUser, SessionDep, SettingsDep, one_or_404
from server.api.responses import BODY, SIGNED_IN, answers, conflict, not_found
from server.api.schemas import Id, Vec3, given
from server.store.models import Cloud, Job, JobStatus, Label, LabelStatus, Run

log = logging.getLogger("stalkbot.viewer")
router = APIRouter(prefix="/viewer", tags=["viewer"], responses=SIGNED_IN)
_starting = threading.Lock()


class ViewerUrl(BaseModel):
    """Where the browser opens the 3-D view, and whether that is another site than the
    console's (``isolated``: Chromium then runs it in a renderer process of its own)."""

    url: str
    isolated: bool
    note: str | None = None


class ShowRequest(BaseModel):
    """A finished run (its cloud with its detections) or a cloud alone, with its labels: one
    of ``run_id`` and ``cloud_id``."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "oneOf": [given("run_id", absent=("cloud_id",)), given("cloud_id", absent=("run_id",))]
        },
    )

    run_id: Id | None = None
    cloud_id: Id | None = None

    @model_validator(mode="after")
    def _one(self) -> ShowRequest:
        if (self.run_id is None) == (self.cloud_id is None):
            raise ValueError("give one of run_id and cloud_id")
        return self


class ShownPublic(BaseModel):
    """What the 3-D view shows: the cloud's ``points``, ``points_shown`` of them drawn."""

    cloud_id: int
    run_id: int | None
    points: int
    points_shown: int
    nodes: list[str]


class PickPublic(BaseModel):
    client_id: int
    run_id: int | None
    point: tuple[float, float, float]


def joints(q: list[float | None]) -> np.ndarray:
    """The state's joint vector as floats (NaN where there is no feedback)."""
    return np.array([np.nan if v is None else v for v in q], dtype=np.float64)


def viewer(request: Request, settings: Any) -> Any:
    """The app's viewer, started on first use, and started again when it has stopped
    underneath the API (its server's thread ended): the next request brings the view back,
    empty until a run or cloud is shown again."""
    with _starting:
        dead = getattr(request.app.state, "viewer", None)
        if dead is not None and not dead.alive:
            log.warning("the 3-D view had stopped; starting it again")
            request.app.state.viewer = None
            try:
                dead.close()  # its arm follower, and whatever of its server is left
            except Exception:  # what crashed may not stop cleanly; the new one is what counts
                log.debug("closing the stopped 3-D view failed", exc_info=True)
        if getattr(request.app.state, "viewer", None) is None:
            from server.services.viewer import Viewer, listen_host

            # On the API's own address (a container publishes both ports from 0.0.0.0), where
            # the console's other loopback name reaches it too.
            v = Viewer(
                listen_host(settings.host),
                settings.viewer_port,
                max_points=settings.viewer_max_points,
            )
            robot = request.app.state.robot
            v.follow_arm(lambda: (robot.pose, joints(robot.state()["q"])), robot.config)
            request.app.state.viewer = v
        return request.app.state.viewer


def viewer_url(request: Request, settings: Any) -> ViewerUrl:
    """The viewer's address as the client can reach it, on another site than the console's when
    there is one (:func:`server.services.viewer.viewer_host`: the ``viewer_host`` setting, else the
    other loopback name), else the host name the client reached the API by (the server may
    listen on 0.0.0.0, which no browser can open); and the viewer's port."""
    from server.services.viewer import viewer_host

    console = request.url.hostname or settings.host
    host, isolated = viewer_host(console, settings.viewer_host)
    note = None
    if not isolated:
        note = (
            f"the 3-D view shares the console's renderer process (both on {console}): a large "
            "cloud can hold up the console; set STALKBOT_VIEWER_HOST to another name or address "
            "of this server"
        )
    host = f"[{host}]" if ":" in host else host
    url = f"{request.url.scheme}://{host}:{viewer(request, settings).port}"
    return ViewerUrl(url=url, isolated=isolated, note=note)


@router.get("", response_model=ViewerUrl)
def where(request: Request, user: CurrentUser, settings: SettingsDep) -> ViewerUrl:
    """The 3-D view's address (viser's client, on the API's machine by another site's name when
    there is one; the console embeds it), and whether it is isolated from the console's."""
    return viewer_url(request, settings)


@router.post(
    "/show",
    response_model=ShownPublic,
    responses=answers(
        BODY,
        not_found("the run or the cloud named does not exist"),
        conflict("the run has no result to show"),
    ),
)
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
    extra = _frames(session, settings, cloud, run)
    try:  # the cloud shown already: only what is on it is sent
        if v.shown is None or v.shown.cloud_key != key:
            raise ValueError("another cloud is shown")
        shown = v.show(key, run_id, None, None, result, overlays, **extra)
    except ValueError:
        points = read_cloud(settings.data / cloud.path)
        shown = v.show(key, run_id, points.xyz, points.rgb, result, overlays, **extra)
    return ShownPublic(
        cloud_id=int(cloud.id or 0),
        run_id=shown.run_id,
        points=len(shown.points),
        points_shown=shown.drawn,
        nodes=shown.nodes,
    )


def _frames(session: Any, settings: Any, cloud: Cloud, run: Run | None) -> dict[str, Any]:
    """The cloud's pose and, for a run on a dataset, its cameras as frusta in the cloud's
    frame with the field of view of the dataset's calibration."""
    import json

    from server.store.models import Dataset

    out: dict[str, Any] = {"pose": None if cloud.pose is None else np.asarray(cloud.pose)}
    dataset_id = cloud.dataset_id if run is None else run.dataset_id
    ds = None if dataset_id is None else session.get(Dataset, dataset_id)
    if ds is None or cloud.pose is None:
        return out
    frames = session.exec(
        select(Cloud).where(Cloud.dataset_id == ds.id, Cloud.frame_index.is_not(None))  # type: ignore[union-attr]
    ).all()
    inv = np.linalg.inv(np.asarray(cloud.pose))
    out["frusta"] = [inv @ np.asarray(f.pose) for f in frames if f.pose is not None]
    try:
        cal = json.loads((settings.data / ds.path / "manifest.json").read_text())["calibration"]
        fy, h, w = float(cal["K"][1][1]), float(cal["height"]), float(cal["width"])
        out["fov_rad"], out["aspect"] = 2.0 * float(np.arctan(h / (2.0 * fy))), w / h
    except (OSError, KeyError, ValueError, TypeError, IndexError):
        pass  # drawn with the default field of view
    return out


class FocusRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    point: Vec3


@router.post("/focus", response_model=ViewerUrl, responses=BODY)
def focus(
    body: FocusRequest, request: Request, user: CurrentUser, settings: SettingsDep
) -> ViewerUrl:
    """Turn the 3-D view's cameras to a point of the shown cloud (e.g. a detection)."""
    v = viewer(request, settings)
    v.focus(tuple(body.point))
    return viewer_url(request, settings)


class MovedEnd(BaseModel):
    label_id: int
    base: tuple[float, float, float] | None
    top: tuple[float, float, float] | None


@router.get("/moved", response_model=list[MovedEnd])
def moved_ends(request: Request, user: CurrentUser) -> list[MovedEnd]:
    """Label ends dragged in the 3-D view and not saved yet (PATCH /api/labels/{id} saves)."""
    v = getattr(request.app.state, "viewer", None)
    moved = {} if v is None else dict(v.moved)
    return [MovedEnd(label_id=k, base=m.get("base"), top=m.get("top")) for k, m in moved.items()]


@router.get(
    "/pick",
    response_model=PickPublic,
    responses=not_found("no point has been picked in the 3-D view yet"),
)
def last_pick(request: Request, user: CurrentUser) -> PickPublic:
    """The last point a click in the 3-D view picked on the shown cloud (404 if none yet)."""
    v = getattr(request.app.state, "viewer", None)
    picks = [] if v is None else list(v.picks.values())
    if not picks:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no point has been picked in the 3-D view")
    p = picks[-1]
    return PickPublic(client_id=p.client_id, run_id=p.run_id, point=p.point)
