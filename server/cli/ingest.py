"""``stalkbot ingest``: a ROS 1 bag, ROS 2 bag or MCAP recording into a dataset
(:mod:`pipeline.recorded.ingest`), or its topics listed; ``stalkbot bench ingest`` times it.

The dataset is the twin's format, so ``stalkbot detect stalks DATASET``, the server and the
console take it. Warnings (a skipped message, dropped NaN points) are printed one a line on
stderr; the summary is one line of JSON on stdout.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path
from typing import Annotated

import typer

from pipeline.recorded.bench import IngestBenchParams
from pipeline.recorded.ingest import IngestParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default, fail, read_model


def ingest(
    bag: Annotated[Path, typer.Argument(help="ROS 1 .bag, ROS 2 bag folder, .mcap or .db3")],
    out: Annotated[
        Path | None, typer.Option("--out", help="new (or empty) dataset folder to write")
    ] = None,
    list_only: Annotated[
        bool, typer.Option("--list", help="only list the topics, types, counts and time span")
    ] = False,
    cloud_topic: Annotated[
        str | None, typer.Option(help="sensor_msgs/PointCloud2 topic: one frame a message")
    ] = None,
    left_topic: Annotated[
        str | None, typer.Option(help="left Image/CompressedImage topic (a stereo pair)")
    ] = None,
    right_topic: Annotated[str | None, typer.Option(help="right image topic")] = None,
    camera_info_topic: Annotated[
        list[str] | None,
        typer.Option(
            help="CameraInfo topics, left then right (default: camera_info beside each image)"
        ),
    ] = None,
    odometry_topic: Annotated[
        str | None, typer.Option(help="nav_msgs/Odometry topic, or none (default: the only one)")
    ] = None,
    joint_topic: Annotated[
        str | None,
        typer.Option(help="sensor_msgs/JointState topic, or none (default: the only one)"),
    ] = None,
    tolerance: Annotated[
        float,
        typer.Option("--tolerance", "--sync-tolerance-s", help="stamps match within this, s"),
    ] = default(IngestParams, "sync_tolerance_s"),
    max_frames: Annotated[int | None, typer.Option(help="stop after this many frames")] = default(
        IngestParams, "max_frames"
    ),
    max_range: Annotated[
        float | None, typer.Option(help="drop points farther from the sensor, metres")
    ] = default(IngestParams, "max_range_m"),
    params: Annotated[
        Path | None, typer.Option("--params", help="IngestParams JSON (options given win)")
    ] = None,
) -> None:
    """Ingest a ROS 1 bag, ROS 2 bag or MCAP into a dataset (or --list its topics)."""
    if list_only:
        from pipeline.recorded.bag import format_summary, list_topics

        print(format_summary(list_topics(bag)))
        return
    if out is None:
        fail("give --out DATASET (a new folder), or --list to see the bag's topics")
    from pipeline.recorded.ingest import ingest_bag
    from pipeline.recorded.topics import IngestTopics

    infos = list(camera_info_topic or [])
    if len(infos) > 2:
        fail(f"--camera-info-topic: at most two (left, right), got {len(infos)}")
    base = read_model(params, IngestParams, "ingest parameters") if params else IngestParams()
    given = {"sync_tolerance_s": tolerance, "max_frames": max_frames, "max_range_m": max_range}
    # An option left at its default does not undo the parameter file's value.
    changed = {k: v for k, v in given.items() if v != default(IngestParams, k)}
    settings = build_model(IngestParams, "ingest parameters", **{**base.model_dump(), **changed})
    topics = IngestTopics(
        cloud=cloud_topic,
        left=left_topic,
        right=right_topic,
        left_info=infos[0] if infos else None,
        right_info=infos[1] if len(infos) > 1 else None,
        odometry=odometry_topic,
        joints=joint_topic,
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            ds = ingest_bag(bag, out, topics, settings)
        finally:
            for w in caught:
                print(f"warning: {w.message}", file=sys.stderr)
    points = sum(int((f.entry.model_extra or {}).get("points", 0)) for f in ds.frames)
    summary = {
        "frames": len(ds.frames),
        "points": points,
        "stereo": ds.manifest.calibration is not None,
        "odometry": any(f.odometry is not None for f in ds.frames),
        "joint_states": ds.manifest.joint_states is not None,
        "warnings": len(caught),
        "out": str(out),
        "time_s": round(time.perf_counter() - t0, 3),
    }
    print(json.dumps(summary))


def bench_ingest(
    frames: Annotated[int, typer.Option(help="PointCloud2 messages per recording")] = default(
        IngestBenchParams, "frames"
    ),
    points: Annotated[int, typer.Option(help="points per message (32 bytes each)")] = default(
        IngestBenchParams, "points"
    ),
    runs: Annotated[int, typer.Option(help="ingests per format (the median is reported)")] = (
        default(IngestBenchParams, "runs")
    ),
    formats: Annotated[
        str | None,
        typer.Option(help="comma-separated: ros1, mcap, ros2-sqlite3, ros2-mcap [ros1,mcap]"),
    ] = None,
    folder: Annotated[
        Path | None, typer.Option(help="where the temporary recordings go [system temp]")
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the figures")] = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time ingest of synthetic lidar PointCloud2 bags (ROS 1, MCAP); print median MB/s."""
    from pipeline.cloud import atomic_write
    from pipeline.recorded.bench import format_bench, ingest_bench

    chosen = {} if formats is None else {"formats": [f.strip() for f in formats.split(",")]}
    params = build_model(IngestBenchParams, "benchmark settings", frames=frames, points=points,
                         runs=runs, folder=folder, **chosen)  # fmt: skip
    result = ingest_bench(params)
    print(format_bench(result))
    if json_out is not None:
        with atomic_write(json_out, "w") as f:
            f.write(json.dumps(result, indent=1))  # type: ignore[arg-type]
    record_run("ingest", params.model_dump(mode="json", exclude={"folder"}), result,
               [f"formats.{f}.median_mb_s" for f in result["formats"]], record=record,
               records_dir=records_dir)  # fmt: skip
