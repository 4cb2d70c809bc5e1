"""Benchmark of the MCAP export: a twin s7 dataset with its run's result, written ``runs``
times; the median, min and max wall seconds and the file's size (target: under 2 s for 5
frames, issue 14).

The dataset is generated into a cache folder on first use and reused after; the caller runs the
pipeline on it (``stalkbot bench mcap`` runs the server's own dataset run,
:func:`server.services.tasks.detect_on_dataset`), so this module needs neither the server nor the
arm.

``stalkbot bench mcap --data-dir CACHE [--compression C] --record`` keeps a run's figures in
BENCHMARKS.md. At ``--scale 1`` the S7's clouds are as many points as at the default scale (its
clouds are downsampled).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.recorded.mcap_export import write_mcap
from pipeline.recorded.params import McapParams
from pipeline.results import DetectionResult

if TYPE_CHECKING:
    from pipeline.twin.dataset import TwinDataset

MCAP_TARGET_S = 2.0
"""Issue 14's target for a 5-frame dataset with its run."""


class McapBenchParams(BaseModel):
    """``runs`` exports of a twin s7 dataset of ``frames`` frames at image ``scale`` (0.5: the
    pipeline C benchmark's, about 0.5 M points a frame) from ``seed``, with a ``pipeline``
    run's result."""

    model_config = ConfigDict(extra="forbid")

    frames: int = Field(5, ge=1, le=50)
    scale: float = Field(0.5, gt=0.0, le=1.0)
    seed: int = Field(1000, ge=0)
    runs: int = Field(5, ge=1, le=100)
    pipeline: Literal["cylinder", "stalks", "grasp"] = "grasp"


def bench_dataset(cache: Path, bench: McapBenchParams) -> TwinDataset:
    """The benchmark's dataset, generated into ``cache`` if not there yet."""
    from pipeline.twin.dataset import load_dataset
    from pipeline.twin.generate import generate_dataset

    path = Path(cache) / f"s7-{bench.seed}-f{bench.frames}-x{bench.scale:g}"
    if not (path / "manifest.json").is_file():
        generate_dataset(path, "s7", bench.seed, bench.frames, scale=bench.scale, stereo=False)
    return load_dataset(path)


def time_exports(
    dataset: TwinDataset,
    result: DetectionResult | None,
    runs: int,
    params: McapParams | None = None,
) -> dict[str, Any]:
    """Export ``dataset`` with ``result`` ``runs`` times into a temporary folder: wall seconds
    (median, min, max), the file's size, points and messages per topic."""
    seconds: list[float] = []
    summary = None
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-mcap-") as tmp:
        for r in range(runs):
            out = Path(tmp) / f"run{r}.mcap"
            t0 = time.perf_counter()
            summary = write_mcap(out, dataset, result, params=params)
            seconds.append(time.perf_counter() - t0)
            out.unlink()
    assert summary is not None
    median = statistics.median(seconds)
    return {
        "frames": len(dataset.frames),
        "points": sum(len(f.cloud()) for f in dataset.frames),
        "stalks": 0 if result is None else len(result.stalks),
        "grasp_points": 0 if result is None else len(result.grasp_points),
        "runs": runs,
        "median_s": round(median, 3),
        "min_s": round(min(seconds), 3),
        "max_s": round(max(seconds), 3),
        "size_mb": round(summary.size_bytes / 1e6, 2),
        "messages": summary.messages,
        "compression": (params or McapParams()).compression,
        "target_s": MCAP_TARGET_S,
        "meets_target": median < MCAP_TARGET_S,
    }
