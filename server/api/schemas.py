"""The API's request and response models (the store's tables are in
:mod:`server.store.models`). Lengths are metres, forces newtons, times UTC; vectors are in the
frame of the cloud they belong to. Every list answers ``{"items": [...], "total": N}``."""

from __future__ import annotations

import contextlib
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from pipeline.registry import PipelineChoice, with_params
from pipeline.results import DetectionResult, PipelineName
from pipeline.strict import whole
from pipeline.twin.cameras import PROFILES
from pipeline.twin.request import TwinRequest
from pipeline.twin.variants import VARIANTS
from server.store.models import JobStatus, LabelStatus, ReadingSource, Role

Item = TypeVar("Item")

TYPICAL_RADIUS_M = 0.011
"""A detection accepted without a radius (pipeline C sizes no stalks) gets the thesis's typical
stalk, 22 mm across (Appendix E); the labeller adjusts it."""

MAX_ID = 2**31 - 1
"""The largest id (and count) a request may give: PostgreSQL's ``integer``, the store's id type
(SQLite's are wider). A larger one is a 422 naming the field, not a database error."""


def _integer(v: Any, info: ValidationInfo) -> Any:
    # where text is read (model_validate_strings: a CSV's values), a text that is an integer
    if info.mode == "string" and isinstance(v, str):
        with contextlib.suppress(ValueError):
            return int(v)
    return whole(v)


# a bound on an Integer goes inside its Annotated, before its validator: after it, the schema's
# minimum and maximum would be lost
Integer = Annotated[int, Field(strict=True), BeforeValidator(_integer)]
"""A JSON integer: JSON Schema's (``3`` or ``3.0``), not ``"3"``, ``3.5`` or ``true``, which
pydantic alone would take (a request's body is read as strictly as its schema is written; a
text read as text, ``model_validate_strings``, gives its number)."""
Id = Annotated[int, Field(strict=True, ge=1, le=MAX_ID), BeforeValidator(_integer)]
"""A row id in a request's body or path (a path's by its route's ``{name:int}``)."""
Index = Annotated[int, Field(strict=True, ge=0, le=MAX_ID), BeforeValidator(_integer)]
"""An index into a list, from 0."""
QueryId = Annotated[int, Field(ge=1, le=MAX_ID)]
"""A row id in a request's query string (its text is the number)."""
MAX_TWIN_FRAMES = 200
"""The most frames a twin job may render, at any scale: each grows its stretch of the field and
writes its files."""
MAX_TWIN_MEGAPIXELS = 1000
"""The most image pixels a twin job may render, in millions: frames x 2 views (left and right)
x the camera's width x height at ``scale``. 54 frames of the flash camera (9 MP) at full
resolution fit, so the console's largest twin (50 frames at scale 1) does."""

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A JSON number (an integer too), not ``"1.5"``, ``false``, NaN or an infinity."""
Vec3 = tuple[Finite, Finite, Finite]
"""x, y, z in metres."""


def given(*fields: str, absent: tuple[str, ...] = ()) -> dict[str, Any]:
    """A JSON Schema branch of a request's cross-field rule (for its ``oneOf`` or ``anyOf``):
    ``fields`` given and not null, ``absent`` left out or null."""
    return {
        "required": list(fields),
        "properties": {
            **{f: {"not": {"type": "null"}} for f in fields},
            **{f: {"type": "null"} for f in absent},
        },
    }


class ErrorPublic(BaseModel):
    """An error the API answers itself (every 4xx but 422, and 503, 507): what is wrong, and
    what to do about it, in a sentence. A 422 answers FastAPI's ``HTTPValidationError``
    instead: ``detail`` is a list of ``{loc, msg, type}``, ``loc`` naming the field."""

    detail: str


class Page(BaseModel, Generic[Item]):
    """A page of a list: ``items`` from ``?offset=`` (at most ``?limit=``), ``total`` in all."""

    items: list[Item]
    total: int


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Me(BaseModel):
    id: int
    name: str
    role: Role


class RobotEventPublic(BaseModel):
    """A robot event: a supervisor transition or fault (``name``: estop, reset, activate, a
    fault's name ...), or an operator's command, with the state it left the robot in."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    time: datetime
    name: str
    state: str
    detail: str
    user_id: int | None


class JobStarted(BaseModel):
    """A job was queued: poll ``GET /api/jobs/{id}``."""

    id: int
    status: JobStatus


class JobPublic(BaseModel):
    """A job of any kind; ``progress`` is the fraction done in [0, 1]."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    kind: str
    status: JobStatus
    progress: float
    message: str
    result: dict[str, Any] | None
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class CloudPublic(BaseModel):
    """A stored cloud: its points, file format, checksum and bounding box (metres), and where
    its frame is: ``pose`` is T_world_cloud (4x4, metres), for a dataset's frame its camera's
    true pose, for a stitched run cloud its first camera's; None when not known (an upload)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    format: str
    points: int
    sha256: str
    size_bytes: int
    has_rgb: bool
    has_normals: bool
    bounds_min: list[float] | None
    bounds_max: list[float] | None
    dataset_id: int | None
    frame_index: int | None
    pose: list[list[float]] | None
    created_at: datetime


class CloudCreated(BaseModel):
    id: int
    points: int


def twin_megapixels(request: TwinRequest) -> float:
    """The image pixels a twin generation renders, in millions (see MAX_TWIN_MEGAPIXELS)."""
    _, width_px, height_px = PROFILES[request.profile].intrinsics(request.scale)
    return request.frames * 2 * width_px * height_px / 1e6


class TwinCreate(TwinRequest):
    """A twin field to generate (:class:`pipeline.twin.request.TwinRequest`: the command line's
    defaults), within what the server stores and takes on: a seed that fits its integer
    column, at most 200 frames (``MAX_TWIN_FRAMES``), and at most 1000 megapixels rendered
    (``MAX_TWIN_MEGAPIXELS``: frames x 2 views x the profile's width x height at ``scale``; the
    flash camera is 9 MP at scale 1, the S7 and the DUO3D smaller), a 422 naming ``frames``."""

    # the request's own bounds and types, stated here so the schema holds them and a body is
    # read strictly (its validators still run)
    profile: str = Field(
        TwinRequest.model_fields["profile"].default, json_schema_extra={"enum": list(PROFILES)}
    )
    seed: Integer = Field(TwinRequest.model_fields["seed"].default, ge=0, le=MAX_ID)
    frames: Integer = Field(TwinRequest.model_fields["frames"].default, ge=1, le=MAX_TWIN_FRAMES)
    row_length_m: Finite | None = TwinRequest.model_fields["row_length_m"].default
    scale: Finite = Field(TwinRequest.model_fields["scale"].default, gt=0.0, le=1.0)
    stereo: bool = Field(TwinRequest.model_fields["stereo"].default, strict=True)
    variant: str = Field(
        TwinRequest.model_fields["variant"].default, json_schema_extra={"enum": list(VARIANTS)}
    )

    @model_validator(mode="after")
    def _server_bounds(self) -> TwinCreate:
        megapixels = twin_megapixels(self)
        if megapixels > MAX_TWIN_MEGAPIXELS:
            raise ValueError(
                f"{self.frames} frames of the {self.profile} camera at scale {self.scale} render "
                f"{megapixels:,.0f} megapixels (2 views a frame); a twin job renders at most "
                f"{MAX_TWIN_MEGAPIXELS:,} (MAX_TWIN_MEGAPIXELS): ask for fewer frames or a "
                "smaller scale"
            )
        return self


class FramePublic(BaseModel):
    index: int
    cloud_id: int | None
    pose: list[list[float]] | None


class DatasetPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    kind: str
    profile: str
    seed: int | None
    frames: int
    has_truth: bool
    created_at: datetime


class DatasetDetail(DatasetPublic):
    """A dataset with its frames (each frame's cloud and true pose) and its truth, if any."""

    frame_list: list[FramePublic]
    truth: dict[str, Any] | None


class RunRequest(PipelineChoice):
    """A detection run on a stored cloud, or on a dataset's frames (stitched by the run); its
    ``params`` over the values of the pipeline's named set ``preset``
    (``GET /api/pipelines/{name}/params``)."""

    model_config = ConfigDict(extra="forbid")

    cloud_id: Id | None = None
    dataset_id: Id | None = None
    up: Vec3 | None = Field(
        None,
        description="the vertical in the cloud's frame (default: the pipeline's; for a "
        "dataset, world +z seen from its first frame)",
    )

    @model_validator(mode="after")
    def _one_input(self) -> RunRequest:
        if (self.cloud_id is None) == (self.dataset_id is None):
            raise ValueError("give exactly one of cloud_id and dataset_id")
        return self


RunCreate = with_params(RunRequest, "RunCreate")
"""A run's request: one model per pipeline, told apart by ``pipeline``, whose ``params`` is
that pipeline's parameter model."""


class RunPublic(BaseModel):
    """A run and its job's state; ``result`` is the result JSON of SPEC section 3, in the frame
    of ``cloud_id`` (for a dataset run: the stitched cloud the run stored)."""

    id: int
    status: JobStatus
    progress: float
    message: str
    pipeline: PipelineName
    cloud_id: int | None
    dataset_id: int | None
    params: dict[str, Any] | None
    timings_s: dict[str, float] | None
    result: DetectionResult | None
    error: str | None
    created_at: datetime
    finished_at: datetime | None


class LabelCreate(BaseModel):
    """A true stalk in a cloud: axis from ``base`` to ``top`` (metres, the cloud's frame; at
    least 0.1 mm apart, a 422 naming ``top`` otherwise), ``radius`` in metres."""

    model_config = ConfigDict(extra="forbid")

    cloud_id: Id
    base: Vec3
    top: Vec3
    radius: Finite = Field(gt=0.0, le=0.1)
    status: LabelStatus = LabelStatus.proposed
    plot_id: Id | None = None


class LabelUpdate(BaseModel):
    """What a labeller may change; absent fields stay (``base`` and ``top`` stay at least 0.1
    mm apart, a 422 naming ``top`` otherwise)."""

    model_config = ConfigDict(extra="forbid")

    base: Vec3 | None = None
    top: Vec3 | None = None
    radius: Finite | None = Field(None, gt=0.0, le=0.1)
    status: LabelStatus | None = None
    plot_id: Id | None = None


class LabelPublic(BaseModel):
    id: int
    cloud_id: int
    base: Vec3
    top: Vec3
    radius: float
    status: LabelStatus
    plot_id: int | None
    detection_id: int | None
    author: str | None
    created_at: datetime
    updated_at: datetime


class PlotCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    row: str = Field(min_length=1, max_length=64)
    plot: str = Field(min_length=1, max_length=64)
    accession: str | None = Field(None, max_length=128)


class PlotPublic(PlotCreate):
    model_config = ConfigDict(from_attributes=True)

    id: int


class ReadingCreate(BaseModel):
    """A penetrometer reading of a labelled stalk or of a plot (``label_id`` or ``plot_id``, or
    both): peak ``force_n`` (N) and stalk ``diameter_m`` (m); a force trace is
    ``force_trace_n`` with ``trace_t_s``, one time per force (the same length: a 422 naming
    ``trace_t_s`` otherwise). ``taken_at`` has a time zone. ``request_id`` makes a retried POST
    store one reading."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "allOf": [
                {"anyOf": [given("label_id"), given("plot_id")]},
                {
                    "anyOf": [
                        given("force_trace_n", "trace_t_s"),
                        given(absent=("force_trace_n", "trace_t_s")),
                    ]
                },
            ]
        },
    )

    label_id: Id | None = None
    plot_id: Id | None = None
    source: ReadingSource = ReadingSource.manual
    force_n: Finite | None = Field(None, ge=0.0, le=2000.0)
    diameter_m: Finite | None = Field(None, gt=0.0, le=0.2)
    force_trace_n: list[Finite] | None = Field(None, max_length=200_000)
    trace_t_s: list[Finite] | None = Field(None, max_length=200_000, validate_default=True)
    taken_by: str | None = Field(None, max_length=64, description="default: the user")
    taken_at: datetime | None = Field(None, description="default: now")
    notes: str = Field("", max_length=2000)
    request_id: str | None = Field(None, min_length=1, max_length=64)

    @field_validator("trace_t_s")
    @classmethod
    def _one_time_per_force(cls, v: list[float] | None, info: ValidationInfo) -> list[float] | None:
        if "force_trace_n" not in info.data:  # refused already, with its own reason
            return v
        forces = info.data["force_trace_n"]
        if (v is None) != (forces is None) or (v is not None and len(v) != len(forces)):
            raise ValueError("force_trace_n and trace_t_s go together, one time per force")
        return v

    @field_validator("taken_at", mode="before")
    @classmethod
    def _text(cls, v: Any) -> Any:
        # pydantic alone would take a number as seconds since 1970
        if v is not None and not isinstance(v, str | datetime):
            raise ValueError("taken_at is a date and time in text, e.g. 2026-06-01T10:00:00Z")
        return v

    @field_validator("taken_at")
    @classmethod
    def _zoned(cls, v: datetime | None) -> datetime | None:
        if v is not None and v.tzinfo is None:
            raise ValueError("taken_at needs a time zone, e.g. 2026-06-01T10:00:00Z")
        return v

    @model_validator(mode="after")
    def _linked(self) -> ReadingCreate:
        if self.label_id is None and self.plot_id is None:
            raise ValueError("a reading belongs to a label or a plot: give label_id or plot_id")
        return self


class ReadingPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    source: ReadingSource
    label_id: int | None
    plot_id: int | None
    force_n: float | None
    diameter_m: float | None
    outcome: str | None
    notes: str
    taken_by: str
    taken_at: datetime
    job_id: int | None
    request_id: str | None


class ReadingDetail(ReadingPublic):
    force_trace_n: list[float] | None
    trace_t_s: list[float] | None
