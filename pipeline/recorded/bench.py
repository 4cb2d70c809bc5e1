"""Benchmark of ingest: synthetic PointCloud2 recordings (a ROS 1 bag and an MCAP file, written
by ``rosbags``) ingested ``runs`` times each; the median throughput in MB/s of PointCloud2
payload (target: at least 50 MB/s, issue 14).

The points are laid out as the Luminar lidar's of the real test bag: x, y, z, intensity float32
at offsets 0, 4, 8, 16, two uint32 times and a uint16 laser id, 32 bytes a point with padding.
The recordings are written once into a temporary folder and removed afterwards; each run
ingests into a fresh dataset folder beside them (the whole dataset: clouds as binary PLY, the
other fields as NPZ, the manifest), and that is removed before the next run.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.recorded.ingest import ingest_bag
from pipeline.recorded.writer import BagWriter, WriteFormat

INGEST_TARGET_MB_S = 50.0
"""Issue 14's target."""

SUFFIX = {"ros1": ".bag", "mcap": ".mcap", "ros2-sqlite3": "", "ros2-mcap": ""}


class IngestBenchParams(BaseModel):
    """``frames`` PointCloud2 messages of ``points`` points (32 bytes each) per recording, in
    each of ``formats``, ingested ``runs`` times; ``seed`` for the points; ``folder`` for the
    temporary files (None: the system's temporary folder)."""

    model_config = ConfigDict(extra="forbid")

    frames: int = Field(20, ge=1, le=1000)
    points: int = Field(500_000, ge=1, le=10_000_000)
    runs: int = Field(3, ge=1, le=50)
    seed: int = Field(0, ge=0)
    formats: list[WriteFormat] = Field(default_factory=lambda: ["ros1", "mcap"], min_length=1)
    folder: Path | None = None


POINT = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "time_sec", "time_nsec", "laser_id"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u4", "<u2"],
        "offsets": [0, 4, 8, 16, 20, 24, 28],
        "itemsize": 32,
    }
)


def lidar_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points of the Luminar layout: a ring of returns 2-60 m around the sensor."""
    pts = np.zeros(n, dtype=POINT)
    r, a = rng.uniform(2.0, 60.0, n), rng.uniform(-np.pi, np.pi, n)
    pts["x"], pts["y"] = r * np.cos(a), r * np.sin(a)
    pts["z"] = rng.uniform(-2.0, 3.0, n)
    pts["intensity"] = rng.uniform(0.0, 1.0, n)
    pts["time_sec"] = 1_600_000_000
    pts["time_nsec"] = np.arange(n, dtype=np.uint32)
    pts["laser_id"] = rng.integers(0, 64, n)
    return pts


def write_lidar_bag(path: Path, fmt: WriteFormat, params: IngestBenchParams) -> int:
    """The benchmark's recording at ``path``; returns its PointCloud2 payload in bytes."""
    rng = np.random.default_rng(params.seed)
    payload = 0
    with BagWriter(path, fmt) as w:
        for i in range(params.frames):
            stamp = 1_600_000_000_000_000_000 + i * 100_000_000
            msg = w.pointcloud2(lidar_points(params.points, rng), stamp, "lidar")
            payload += len(msg.data)
            w.write("/points", msg, stamp)
    return payload


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size


def ingest_bench(params: IngestBenchParams) -> dict[str, Any]:
    """Per format: the recording's size, its PointCloud2 payload, the runs' seconds and the
    median MB/s (10^6 bytes of payload per second)."""
    out: dict[str, Any] = {"target_mb_s": INGEST_TARGET_MB_S, "formats": {}}
    with tempfile.TemporaryDirectory(prefix="stalkbot-ingest-", dir=params.folder) as tmp:
        root = Path(tmp)
        for fmt in params.formats:
            bag = root / f"bench-{fmt}{SUFFIX[fmt]}"
            payload = write_lidar_bag(bag, fmt, params)
            seconds = []
            for k in range(params.runs):
                dataset = root / f"dataset-{fmt}-{k}"
                t0 = time.perf_counter()
                ds = ingest_bag(bag, dataset)
                seconds.append(time.perf_counter() - t0)
                frames = len(ds.frames)
                shutil.rmtree(dataset)
            median = statistics.median(seconds)
            out["formats"][fmt] = {
                "frames": frames,
                "points_per_frame": params.points,
                "bag_mb": round(_size(bag) / 1e6, 1),
                "pointcloud2_mb": round(payload / 1e6, 1),
                "seconds": [round(s, 3) for s in seconds],
                "median_s": round(median, 3),
                "median_mb_s": round(payload / 1e6 / median, 1),
            }
            if bag.is_dir():
                shutil.rmtree(bag)
            else:
                bag.unlink()
    rates = [f["median_mb_s"] for f in out["formats"].values()]
    out["meets_target"] = min(rates) >= INGEST_TARGET_MB_S
    return out


def format_bench(result: dict[str, Any]) -> str:
    """The lines ``stalkbot bench ingest`` prints."""
    lines = []
    for fmt, f in result["formats"].items():
        lines.append(
            f"{fmt:<13} {f['frames']} frames x {f['points_per_frame']:,} points: "
            f"{f['pointcloud2_mb']:.0f} MB of PointCloud2 (bag {f['bag_mb']:.0f} MB), median "
            f"{f['median_s']:.2f} s = {f['median_mb_s']:.0f} MB/s "
            f"(runs {', '.join(f'{s:.2f}' for s in f['seconds'])} s)"
        )
    verdict = "meets" if result["meets_target"] else "MISSES"
    lines.append(f"target >= {result['target_mb_s']:.0f} MB/s: {verdict}")
    return "\n".join(lines)
