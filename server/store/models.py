"""The store's tables (SQLModel), one class per table, with what each column means and its unit.

Files live in the data directory (clouds, datasets); the tables hold their paths relative to it,
checksums and metadata. Vectors are JSON lists in metres in the frame of the cloud they belong
to; times are UTC. The API's request and response models are in :mod:`server.api.schemas`.
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

import sqlalchemy as sa
from sqlalchemy.types import TypeDecorator
from sqlmodel import Column, Field, SQLModel

# Named constraints: migrations can then drop and alter them on SQLite and PostgreSQL alike.
SQLModel.metadata.naming_convention = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every database (SQLite forgets the zone)."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError("datetimes in the store must be timezone-aware")
        return None if value is None else value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _time(**kw: Any) -> Any:
    return Field(default_factory=utcnow, sa_column=Column(UTCDateTime(), nullable=False, **kw))


def _json(nullable: bool = True) -> Any:
    return Field(default=None, sa_column=Column(sa.JSON(), nullable=nullable))


class Role(StrEnum):
    """What a user may do; each role may do everything the ones before it may."""

    viewer = "viewer"
    labeller = "labeller"
    operator = "operator"

    @property
    def rank(self) -> int:
        return list(Role).index(self)


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    cancelled = "cancelled"


class LabelStatus(StrEnum):
    proposed = "proposed"
    accepted = "accepted"
    rejected = "rejected"


class ReadingSource(StrEnum):
    automated = "automated"
    manual = "manual"


class User(SQLModel, table=True):
    """A person or script with a role; the token is stored as its SHA-256 only."""

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True, index=True, max_length=64)
    role: Role = Field(sa_column=Column(sa.String(16), nullable=False))
    token_hash: str = Field(unique=True, index=True, max_length=64)
    created_at: datetime = _time()


class Job(SQLModel, table=True):
    """Anything that runs off the request: a detection run, a twin, a capture, a routine.

    ``progress`` is the fraction done in [0, 1] and ``message`` the current step; ``result`` is
    the job's JSON when done, ``error`` the reason when it failed."""

    id: int | None = Field(default=None, primary_key=True)
    kind: str = Field(index=True, max_length=32)
    status: JobStatus = Field(
        default=JobStatus.queued, sa_column=Column(sa.String(16), nullable=False, index=True)
    )
    progress: float = 0.0
    message: str = ""
    params: dict[str, Any] | None = _json()
    result: dict[str, Any] | None = _json()
    error: str | None = None
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: datetime = _time()
    started_at: datetime | None = Field(default=None, sa_column=Column(UTCDateTime()))
    finished_at: datetime | None = Field(default=None, sa_column=Column(UTCDateTime()))


class Dataset(SQLModel, table=True):
    """A folder of frames in the twin's manifest format (twin, capture or recording)."""

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=200)
    kind: str = Field(max_length=32, description="twin, capture, ingest")
    path: str = Field(description="folder, relative to the data directory")
    profile: str = Field(max_length=32)
    seed: int | None = None
    frames: int
    manifest_sha256: str = Field(max_length=64)
    has_truth: bool = False
    generator: dict[str, Any] | None = _json()
    job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: datetime = _time()


class Cloud(SQLModel, table=True):
    """A point cloud file: uploaded, a dataset frame's, or stitched from a dataset by a run."""

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=200)
    path: str = Field(description="file, relative to the data directory")
    format: str = Field(max_length=8)
    points: int
    sha256: str = Field(max_length=64, index=True)
    size_bytes: int
    has_rgb: bool
    has_normals: bool
    bounds_min: list[float] | None = _json()
    bounds_max: list[float] | None = _json()
    dataset_id: int | None = Field(
        default=None, foreign_key="dataset.id", ondelete="CASCADE", index=True
    )
    frame_index: int | None = Field(default=None, description="None: stitched or uploaded")
    pose: list[list[float]] | None = _json()
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: datetime = _time()
    deleted_at: datetime | None = Field(default=None, sa_column=Column(UTCDateTime()))


class Run(SQLModel, table=True):
    """A detection run: its id is its job's. The input is a cloud, or a dataset whose frames
    the run stitches into ``cloud_id`` (the frame its result is in)."""

    id: int = Field(foreign_key="job.id", primary_key=True, ondelete="CASCADE")
    pipeline: str = Field(max_length=16, index=True)
    params: dict[str, Any] | None = _json()
    cloud_id: int | None = Field(default=None, foreign_key="cloud.id", index=True)
    dataset_id: int | None = Field(default=None, foreign_key="dataset.id", index=True)
    timings_s: dict[str, float] | None = _json()
    run_key: str | None = Field(
        default=None,
        max_length=64,
        index=True,
        description="dataset checksum + pipeline + parameters hashed (pipeline/batch.py): a "
        "batch finds the runs it has already done by it",
    )


class Detection(SQLModel, table=True):
    """Stalk ``k`` of a run's result (its axis from ``base`` to ``top``, metres)."""

    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="run.id", ondelete="CASCADE", index=True)
    k: int
    base: list[float] = Field(sa_column=Column(sa.JSON(), nullable=False))
    top: list[float] = Field(sa_column=Column(sa.JSON(), nullable=False))
    radius_m: float | None = None
    score: float | None = None

    __table_args__ = (sa.UniqueConstraint("run_id", "k"),)


class Plot(SQLModel, table=True):
    """A breeding plot: what breeders index by (row, plot, accession)."""

    id: int | None = Field(default=None, primary_key=True)
    row: str = Field(max_length=64)
    plot: str = Field(max_length=64)
    accession: str | None = Field(default=None, max_length=128)
    created_at: datetime = _time()

    __table_args__ = (sa.UniqueConstraint("row", "plot"),)


class Label(SQLModel, table=True):
    """A true stalk marked in a cloud's frame: axis from ``base`` to ``top`` and radius, in
    metres; who marked it and where it stands in review."""

    id: int | None = Field(default=None, primary_key=True)
    cloud_id: int = Field(foreign_key="cloud.id", index=True)
    base: list[float] = Field(sa_column=Column(sa.JSON(), nullable=False))
    top: list[float] = Field(sa_column=Column(sa.JSON(), nullable=False))
    radius_m: float
    status: LabelStatus = Field(
        default=LabelStatus.proposed, sa_column=Column(sa.String(16), nullable=False)
    )
    plot_id: int | None = Field(default=None, foreign_key="plot.id", ondelete="SET NULL")
    detection_id: int | None = Field(default=None, foreign_key="detection.id", ondelete="SET NULL")
    author_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: datetime = _time()
    updated_at: datetime = _time()


class Reading(SQLModel, table=True):
    """A rind penetrometer reading: peak force (N) and stalk diameter (m), automated (with its
    force trace) or manual; of a labelled stalk or of a plot; who took it and when."""

    id: int | None = Field(default=None, primary_key=True)
    source: ReadingSource = Field(sa_column=Column(sa.String(16), nullable=False, index=True))
    force_n: float | None = None
    diameter_m: float | None = None
    label_id: int | None = Field(default=None, foreign_key="label.id", index=True)
    plot_id: int | None = Field(default=None, foreign_key="plot.id", index=True)
    force_trace_n: list[float] | None = _json()
    trace_t_s: list[float] | None = _json()
    outcome: str | None = Field(default=None, max_length=16)
    notes: str = ""
    taken_by: str = Field(max_length=64)
    taken_at: datetime = _time()
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")
    request_id: str | None = Field(
        default=None, max_length=64, unique=True, description="client's idempotency key"
    )


class RobotEvent(SQLModel, table=True):
    """A supervisor event (state change, fault, e-stop) or an operator's robot command."""

    id: int | None = Field(default=None, primary_key=True)
    time: datetime = _time(index=True)
    name: str = Field(max_length=64)
    state: str = Field(max_length=32)
    detail: str = ""
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")


class Batch(SQLModel, table=True):
    """A batch of detection runs over many datasets (``stalkbot batch``, ``POST /api/batches``):
    its pipeline and validated parameters, where it ran, and its summary when it ended."""

    id: int | None = Field(default=None, primary_key=True)
    job_id: int | None = Field(default=None, foreign_key="job.id", ondelete="SET NULL")
    pipeline: str = Field(max_length=16)
    params: dict[str, Any] | None = _json()
    engine: str = Field(max_length=16, description="local or ray")
    workers: int
    status: str = Field(default="running", max_length=16, description="running, done, ...")
    summary: dict[str, Any] | None = _json()
    user_id: int | None = Field(default=None, foreign_key="user.id", ondelete="SET NULL")
    created_at: datetime = _time()
    finished_at: datetime | None = Field(default=None, sa_column=Column(UTCDateTime()))


class BatchItem(SQLModel, table=True):
    """One dataset of a batch: done (its run), skipped (an earlier run with the same key),
    or failed (the reason); the pipeline's seconds and the run's score when it has truth."""

    id: int | None = Field(default=None, primary_key=True)
    batch_id: int = Field(foreign_key="batch.id", ondelete="CASCADE", index=True)
    position: int
    name: str = Field(max_length=500, description="the dataset as the batch was given it")
    dataset_id: int | None = Field(default=None, foreign_key="dataset.id", ondelete="SET NULL")
    run_id: int | None = Field(default=None, foreign_key="run.id", ondelete="SET NULL")
    status: str = Field(max_length=16, description="done, skipped, failed")
    error: str | None = None
    seconds: float | None = None
    score: dict[str, Any] | None = _json()
