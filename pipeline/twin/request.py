"""What a twin generation is asked for: the request model the command line and the server
share (light to import: the renderer is not loaded with it)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, field_validator

from pipeline.twin.cameras import PROFILES
from pipeline.twin.variants import DEFAULT_VARIANT, known_variant


class TwinRequest(BaseModel):
    """What to generate: the camera ``profile``, the ``seed``, ``frames`` (one every 0.1 m),
    the row's length (None: just what the frames see), the image ``scale`` (a fraction of the
    camera's full resolution), whether to add OpenCV ``stereo`` clouds and the field's ``variant``
    (:mod:`pipeline.twin.variants`; ``mixed``, the default mix). The command line's
    and the server's defaults; :func:`pipeline.twin.generate.generate_dataset` checks its
    arguments with it."""

    model_config = ConfigDict(extra="forbid")

    profile: str = "flash"
    seed: int = 0
    frames: int = 5
    row_length_m: float | None = None
    scale: float = 0.5
    stereo: bool = True
    variant: str = DEFAULT_VARIANT

    @field_validator("variant")
    @classmethod
    def _variant(cls, v: str) -> str:
        return known_variant(v)

    @field_validator("profile")
    @classmethod
    def _profile(cls, v: str) -> str:
        if v not in PROFILES:
            raise ValueError(f"unknown profile {v!r}; use one of {', '.join(PROFILES)}")
        return v

    @field_validator("seed")
    @classmethod
    def _seed(cls, v: int) -> int:
        if v < 0:
            raise ValueError(f"seed must be >= 0, got {v}")
        return v

    @field_validator("frames")
    @classmethod
    def _frames(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"frames must be at least 1, got {v}")
        return v

    @field_validator("scale")
    @classmethod
    def _scale(cls, v: float) -> float:
        if not 0.0 < v <= 1.0:
            raise ValueError(f"scale must be in (0, 1], got {v}")
        return v
