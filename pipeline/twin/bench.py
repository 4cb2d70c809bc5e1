"""Benchmark of twin generation: wall and CPU time, dataset size, stereo depth error.

Each run generates one dataset (seeds ``seed``, ``seed + 1``, ...) into a temporary directory
and measures the generation's wall-clock and process CPU seconds (all threads), the files'
total size and, with stereo clouds, the median relative depth error of the OpenCV stereo cloud
on the stalks of the first frame (:func:`pipeline.twin.quality.stereo_depth_error`).
"""

from __future__ import annotations

import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline.twin.cameras import PROFILES


class TwinBenchParams(BaseModel):
    """``runs`` generations (the median is reported) of ``frames`` frames of ``profile`` at
    image ``scale``, from seed ``seed`` on, with OpenCV stereo clouds if ``stereo``."""

    model_config = ConfigDict(extra="forbid")

    profile: str = "flash"
    scale: float = Field(0.5, gt=0.0, le=1.0)
    frames: int = Field(5, ge=1)
    runs: int = Field(3, ge=1)
    seed: int = Field(1, ge=0)
    stereo: bool = True

    @field_validator("profile")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in PROFILES:
            raise ValueError(f"unknown profile {v!r}; use one of {', '.join(PROFILES)}")
        return v


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def twin_bench(params: TwinBenchParams) -> dict[str, Any]:
    """Median wall and CPU seconds, size (MB) and stereo depth error over the runs."""
    from pipeline.twin.generate import generate_dataset
    from pipeline.twin.quality import stereo_depth_error

    wall, cpu, size, errors = [], [], [], []
    for r in range(params.runs):
        with tempfile.TemporaryDirectory(prefix="stalkbot-bench-twin-") as tmp:
            out = Path(tmp) / "ds"
            t0, c0 = time.perf_counter(), _cpu_s()
            ds = generate_dataset(out, params.profile, params.seed + r, params.frames, None,
                                  params.scale, stereo=params.stereo)  # fmt: skip
            wall.append(time.perf_counter() - t0)
            cpu.append(_cpu_s() - c0)
            size.append(sum(p.stat().st_size for p in out.rglob("*") if p.is_file()))
            if params.stereo:
                errors.append(stereo_depth_error(ds, 0).median_rel)
    return {
        **params.model_dump(),
        "image": f"{ds.calibration.width}x{ds.calibration.height}",
        "wall_s_median": round(statistics.median(wall), 2),
        "cpu_s_median": round(statistics.median(cpu), 2),
        "size_mb_median": round(statistics.median(size) / 1e6, 1),
        "stereo_median_rel_depth_error_on_stalks": (
            round(statistics.median(errors), 5) if errors else None
        ),
    }
