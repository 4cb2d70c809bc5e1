"""Plain-data results every pipeline returns: stalks, grasp points and the detection result.

These are the result JSON of SPEC section 3, shared by ``stalkbot detect --json``, the REST API
and batch runs. Coordinates are metres in the frame of the input cloud.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.cloud import atomic_write
from pipeline.errors import InputFileError

Vec3 = tuple[float, float, float]
PipelineName = Literal["cylinder", "stalks", "grasp"]


class JsonFile(BaseModel):
    """A model stored as one JSON file: atomic :meth:`write`, strict :meth:`read`."""

    file_kind: ClassVar[str] = "JSON file of this kind"

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the model as indented JSON, atomically."""
        p = Path(path)
        with atomic_write(p, "w") as f:
            f.write(self.model_dump_json(indent=2))  # type: ignore[arg-type]
        return p

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> Self:
        """Read and validate; every failure is an :class:`InputFileError` naming the file."""
        p = Path(path)
        try:
            return cls.model_validate(read_json(p))
        except ValidationError as exc:
            raise InputFileError(
                p, f"not a {cls.file_kind}: {first_validation_error(exc)}"
            ) from exc


class Stalk(BaseModel):
    """A detected stalk: its axis from ``base`` (at the ground, or the lowest point seen) to
    ``top`` (the highest point seen), in metres; ``radius`` in metres or None if not estimated."""

    model_config = ConfigDict(extra="allow")

    base: Vec3
    top: Vec3
    radius: float | None = Field(default=None, ge=0.0, description="stalk radius, metres")
    score: float = Field(default=0.0, description="pipeline-specific confidence (votes, inliers)")


class GraspPoint(BaseModel):
    """A place to grip a stalk: ``position`` in metres; ``stalk`` is an index into ``stalks``."""

    model_config = ConfigDict(extra="allow")

    position: Vec3
    stalk: int | None = None
    reachable: bool | None = None
    confidence: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="how surely a stalk is under it, from pipeline C's check "
        "(pipeline/grasp/check.py); None: not checked",
    )


class DetectionResult(JsonFile):
    """The result JSON of SPEC section 3."""

    file_kind: ClassVar[str] = "detection result"

    model_config = ConfigDict(extra="allow")

    pipeline: PipelineName
    stalks: list[Stalk] = Field(default_factory=list)
    grasp_points: list[GraspPoint] = Field(default_factory=list)
    target: int | None = None
    timings_s: dict[str, float] = Field(default_factory=dict)
    params: dict[str, Any] = Field(default_factory=dict)
    reason: str | None = Field(
        default=None, description="why the result is empty, when it is (e.g. all points pruned)"
    )


def read_json(path: Path) -> Any:
    """Read a JSON file, turning every way it can fail into an :class:`InputFileError`."""
    if not path.exists():
        raise InputFileError(path, "no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputFileError(path, f"not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(path, f"could not be read ({exc})") from exc


def first_validation_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(x) for x in err["loc"]) or "top level"
    return f"{where}: {err['msg']}"
