"""``POST /api/datasets/ingest``: a recording (a ROS 1 ``.bag`` or an ``.mcap`` file) uploaded
and ingested as a job into a dataset (:mod:`pipeline.recorded.ingest`).

The upload is streamed to ``recordings/<uuid>.<suffix>`` in the data directory (the raw record,
kept with the dataset it became), then a worker ingests it into ``datasets/<uuid>`` and the
dataset is recorded like a twin's. A recording that cannot be ingested fails the job with the
one-line reason; no dataset is recorded, its folder never appears, and the recording is removed.
"""

import uuid
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Form, HTTPException, UploadFile, status
from pydantic import ValidationError, WithJsonSchema
from sqlmodel import Session

from pipeline.recorded.ingest import IngestParams
from pipeline.recorded.topics import IngestTopics
from server.api.deps import JobsDep, Operator, SettingsDep
from server.api.responses import JOB, OPERATOR, SIGNED_IN, UPLOAD, answers, invalid
from server.api.schemas import JobStarted
from server.api.uploads import save_upload
from server.services.tasks import ingest_recording
from server.store.datasets import record_dataset
from server.store.models import Job

router = APIRouter(prefix="/datasets", tags=["datasets"], responses=SIGNED_IN)

UPLOAD_SUFFIXES = (".bag", ".mcap")
"""Single-file recordings an upload may be (a ROS 2 bag folder is not one file)."""

Topic = Annotated[str | None, Form(max_length=256)]
FormNumber = Annotated[float | None, Form(), WithJsonSchema({"type": "number"})]
"""A number a form may give (a form has no null: a field left out is None)."""
FORM_FIELDS = {"sync_tolerance_s": "tolerance_s", "max_range_m": "max_range_m"}
"""The form's field of each :class:`IngestParams` field it sets."""


@router.post(
    "/ingest",
    response_model=JobStarted,
    status_code=status.HTTP_202_ACCEPTED,
    responses=answers(OPERATOR, UPLOAD, JOB),
)
def ingest(
    file: UploadFile,
    user: Operator,
    jobs: JobsDep,
    settings: SettingsDep,
    cloud_topic: Topic = None,
    left_topic: Topic = None,
    right_topic: Topic = None,
    camera_info_topic: Annotated[
        list[str] | None, Form(max_length=2, description="the left camera's, then the right's")
    ] = None,
    odometry_topic: Topic = None,
    joint_topic: Topic = None,
    tolerance_s: FormNumber = None,
    max_range_m: FormNumber = None,
) -> JobStarted:
    """Ingest a recording (multipart ``file``: a ROS 1 .bag or an .mcap) into a dataset as a
    job; topics are picked from the recording unless named (``camera_info_topic`` twice: the
    left camera's, then the right's); the job's result names the dataset."""
    name = Path(file.filename or "").name
    suffix = Path(name).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"{name or 'the upload'}: a recording to ingest ends in "
            f"{' or '.join(UPLOAD_SUFFIXES)} (a ROS 2 bag folder: upload its .mcap file)",
        )
    infos = [t for t in (camera_info_topic or []) if t]
    values: dict[str, Any] = {"sync_tolerance_s": tolerance_s, "max_range_m": max_range_m}
    try:
        params = IngestParams(**{k: v for k, v in values.items() if v is not None})
    except ValidationError as exc:
        err = exc.errors()[0]
        field = FORM_FIELDS[str(err["loc"][0])]
        raise invalid(("body", field), err["msg"], err["type"]) from exc
    topics = IngestTopics(
        cloud=cloud_topic or None,
        left=left_topic or None,
        right=right_topic or None,
        left_info=infos[0] if infos else None,
        right_info=infos[1] if len(infos) > 1 else None,
        odometry=odometry_topic or None,
        joints=joint_topic or None,
    )
    jobs.admit("ingest", user.id)  # before the upload is kept: a refused ingest keeps nothing
    bag, _ = save_upload(file, settings.data / "recordings", suffix, lambda tmp: None)
    rel = f"datasets/{uuid.uuid4().hex}"
    (settings.data / "datasets").mkdir(parents=True, exist_ok=True)
    label = f"ingest {name}"[:200]
    record = {
        "recording": str(bag.relative_to(settings.data)),
        "name": name,
        "topics": topics.model_dump(exclude_none=True),
        "params": params.model_dump(mode="json", exclude={"stereo"}),
    }

    def store(session: Session, job: Job, facts: dict[str, Any]) -> dict[str, Any]:
        ds = record_dataset(session, job, facts, rel, label, "ingest")
        return {
            "dataset_id": ds.id,
            "frames": len(facts["frames"]),
            "points": sum(f["points"] for f in facts["frames"]),
            "warnings": facts["warnings"],
            "warning_count": facts["warning_count"],
        }

    try:
        job = jobs.submit(
            "ingest",
            ingest_recording,
            (
                str(bag),
                str(settings.data / rel),
                name,
                topics.model_dump(),
                params.model_dump(mode="json"),
            ),
            store,
            params=record,
            user_id=user.id,
        )
    except BaseException:
        bag.unlink(missing_ok=True)  # no job will read it
        raise
    return JobStarted(id=int(job.id or 0), status=job.status)
