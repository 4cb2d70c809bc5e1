"""``/api/clouds``: upload a cloud (PLY, PCD or NPZ), read its facts, download its file.

An upload is written to a temporary file in the data directory, read back in full (so a file
that is not a cloud, or a truncated one, is refused with the reader's message and nothing is
kept), then renamed into place and recorded in one step.
"""

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, UploadFile, status
from fastapi.responses import FileResponse
from sqlmodel import select

from pipeline.cloud import CLOUD_SUFFIXES
from pipeline.errors import InputFileError
from server.api.deps import CloudDep, CurrentUser, Labeller, PagingDep, SessionDep, SettingsDep
from server.api.responses import (
    FILE_GONE,
    LABELLER,
    PATH_ID,
    SIGNED_IN,
    UPLOAD,
    answers,
    binary_file,
)
from server.api.schemas import CloudCreated, CloudPublic, Page, QueryId
from server.api.uploads import save_upload
from server.services.tasks import cloud_facts
from server.store.models import Cloud, utcnow

router = APIRouter(prefix="/clouds", tags=["clouds"], responses=SIGNED_IN)


@router.post(
    "",
    response_model=CloudCreated,
    status_code=status.HTTP_201_CREATED,
    responses=answers(LABELLER, UPLOAD),
)
def upload_cloud(
    file: UploadFile, session: SessionDep, user: Labeller, settings: SettingsDep
) -> CloudCreated:
    """Store a cloud file (multipart field ``file``): PLY (binary or ASCII), PCD or NPZ."""
    name = Path(file.filename or "cloud").name
    suffix = Path(name).suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"{name}: a cloud file ends in {', '.join(CLOUD_SUFFIXES)}",
        )

    def check(tmp: Path) -> dict[str, Any]:
        try:
            return cloud_facts(tmp)
        except InputFileError as exc:  # it names the temporary file: name the upload instead
            raise InputFileError(name, exc.problem) from None

    path, facts = save_upload(file, settings.data / "clouds", suffix, check)
    rel = path.relative_to(settings.data).as_posix()
    cloud = Cloud(name=name, path=rel, user_id=user.id, **facts)
    session.add(cloud)
    try:
        session.commit()
    except BaseException:
        (settings.data / rel).unlink(missing_ok=True)
        raise
    return CloudCreated(id=int(cloud.id or 0), points=cloud.points)


@router.get("", response_model=Page[CloudPublic])
def list_clouds(
    session: SessionDep,
    user: CurrentUser,
    paging: PagingDep,
    dataset_id: Annotated[QueryId | None, Query(description="only this dataset's clouds")] = None,
) -> Page[CloudPublic]:
    """Stored clouds, newest first."""
    query = select(Cloud).where(Cloud.deleted_at.is_(None)).order_by(Cloud.id.desc())  # type: ignore[union-attr]
    if dataset_id is not None:
        query = query.where(Cloud.dataset_id == dataset_id)
    rows, total = paging.page(session, query)
    return Page(items=[CloudPublic.model_validate(c) for c in rows], total=total)


@router.get("/{cloud_id:int}", response_model=CloudPublic, responses=PATH_ID)
def get_cloud(cloud: CloudDep, user: CurrentUser) -> CloudPublic:
    """A cloud's points, format, checksum and bounds (metres)."""
    return CloudPublic.model_validate(cloud)


@router.get(
    "/{cloud_id:int}/file",
    response_class=FileResponse,
    responses=answers(
        binary_file("the cloud's file as stored (PLY, PCD or NPZ)"), PATH_ID, FILE_GONE
    ),
)
def cloud_file(cloud: CloudDep, user: CurrentUser, settings: SettingsDep) -> FileResponse:
    """The cloud's file as stored."""
    path = settings.data / cloud.path
    if not path.is_file():
        raise HTTPException(status.HTTP_410_GONE, f"cloud {cloud.id}: its file is missing")
    return FileResponse(path, filename=cloud.name, media_type="application/octet-stream")


@router.delete(
    "/{cloud_id:int}", status_code=status.HTTP_204_NO_CONTENT, responses=answers(LABELLER, PATH_ID)
)
def delete_cloud(cloud: CloudDep, session: SessionDep, user: Labeller) -> None:
    """Hide a cloud: it is no longer listed and takes no new labels or runs; its labels,
    runs and readings are kept."""
    cloud.deleted_at = utcnow()
    session.add(cloud)
    session.commit()
