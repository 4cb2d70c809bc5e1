"""Parameter models of recorded data's export: how an MCAP export times and draws things
(:class:`McapParams`), apart from the export (:mod:`.mcap_export`) so that the messages it is
made of (:mod:`.foxglove_messages`) can read them without importing the export.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

RGBA = tuple[float, float, float, float]
"""A colour: red, green, blue and alpha in [0, 1]."""


class McapParams(BaseModel):
    """How an export times and draws things. Ours (no thesis table covers a viewer): a 0.1 s
    frame spacing plays a twin row at the twin's 1 m/s over its 0.1 m frame steps; sizes are
    what reads well around a 10 mm stalk at the mast camera's 1 m. Chunks are LZ4: float32
    coordinates hardly compress, and zstd saves little of a twin s7 export's size for several
    times the time (compare with ``stalkbot bench mcap --compression``)."""

    model_config = ConfigDict(extra="forbid")

    frame_spacing_s: float = Field(0.1, gt=0.0, le=3600.0, description="frames without stamps")
    trace_gap_s: float = Field(1.0, ge=0.0, le=3600.0, description="between placed traces")
    grasp_diameter_m: float = Field(0.03, gt=0.0, le=1.0)
    radius_unknown_m: float = Field(0.01, gt=0.0, le=1.0, description="a stalk without radius")
    line_px: float = Field(2.0, gt=0.0, le=50.0, description="axis lines, screen pixels")
    text_px: float = Field(14.0, gt=0.0, le=200.0, description="text, screen pixels")
    stalk_rgba: RGBA = (0.1, 0.6, 1.0, 0.6)
    target_rgba: RGBA = (1.0, 0.85, 0.0, 0.8)
    label_rgba: RGBA = (1.0, 0.2, 0.8, 0.45)
    grasp_rgba: RGBA = (0.2, 1.0, 0.2, 1.0)
    unreachable_rgba: RGBA = (1.0, 0.3, 0.1, 1.0)
    compression: Literal["zstd", "lz4", "none"] = "lz4"
