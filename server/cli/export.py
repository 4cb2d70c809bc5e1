"""``stalkbot export``: the store in other systems' formats.

``stalkbot export brapi`` writes the penetrometer readings and stalk counts as BrAPI v2.1 JSON
(:mod:`server.services.export.brapi_export`) to a folder, and/or posts them to a BrAPI server
(:mod:`server.services.export.brapi_push`). The store is the server's: ``--data``, else
``STALKBOT_DATA`` / ``DATABASE_URL``, else the user's data folder.

``stalkbot export mcap`` writes a dataset (with a result JSON) or a stored run (with its labels
and readings) as an MCAP file for Foxglove (:mod:`pipeline.recorded.mcap_export`,
:mod:`server.services.export.mcap_run`); ``stalkbot bench mcap`` times that export.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from pipeline.recorded.mcap_bench import McapBenchParams
from pipeline.recorded.mcap_export import McapSummary
from pipeline.recorded.params import McapParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import Data, build_model, default, fail, open_store
from server.services.export.brapi_push import PushParams


def export_brapi(
    out: Annotated[
        Path | None,
        typer.Option(help="folder to write the three JSON files to (new, or empty)"),
    ] = None,
    data: Data = None,
    push: Annotated[
        str | None,
        typer.Option(help="post to this BrAPI server (its base URL, .../brapi/v2)"),
    ] = None,
    token: Annotated[
        str | None,
        typer.Option(help="the BrAPI server's bearer token", envvar="STALKBOT_BRAPI_TOKEN"),
    ] = None,
    study: Annotated[
        str | None, typer.Option(help="studyDbId to put on every unit and observation")
    ] = None,
    batch_size: Annotated[int, typer.Option(help="objects per POST when pushing")] = default(
        PushParams, "batch_size"
    ),
    timeout: Annotated[float, typer.Option(help="seconds each POST may take")] = default(
        PushParams, "timeout_s"
    ),
) -> None:
    """Export penetrometer readings and stalk counts as BrAPI v2.1 JSON (a folder, a server).

    The folder gets observationvariables.json, observationunits.json and observations.json,
    each a whole BrAPI list response; it appears complete or not at all. With --push the same
    objects are posted to a BrAPI server (variables, units, observations, in batches), with the
    server's own DbIds put in where one object names another.
    """
    from sqlmodel import Session

    from server.services.export.brapi_export import export_store, level_of, write_folder
    from server.services.export.brapi_push import base_url
    from server.services.export.brapi_push import push as post

    if out is None and push is None:
        fail("give --out DIR to write the export, --push URL to post it, or both")
    if (push is None) != (token is None):
        fail("--push and --token go together: the BrAPI server's URL and its bearer token")
    params = build_model(PushParams, "push settings", batch_size=batch_size, timeout_s=timeout)
    if push is not None:
        base_url(push)  # a bad URL fails before anything is read or written
    if out is not None and out.exists() and (not out.is_dir() or any(out.iterdir())):
        fail(f"{out} already exists and is not an empty folder; choose a new one")

    _, engine = open_store(data)
    try:
        with Session(engine) as session:
            export = export_store(session, study_db_id=study)
    finally:
        engine.dispose()
    for warning in export.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    levels = [level_of(u) for u in export.units]
    counts = (
        f"{len(export.variables)} variables, {len(export.units)} observation units "
        f"({levels.count('plot')} plots, {levels.count('plant')} plants), "
        f"{len(export.observations)} observations"
    )
    if out is not None:
        write_folder(export, out)
        print(f"wrote {out}: {counts}")
    if push is not None and token is not None:
        report = post(export, push, token, params, progress=lambda m: print(m, flush=True))
        print(f"pushed to {base_url(push)}: {report.summary()} in {report.requests} requests")


Compression = Annotated[str, typer.Option(help="MCAP chunk compression: lz4, zstd or none")]


def _summary_line(summary: McapSummary) -> str:
    topics = ", ".join(f"{t} {n}" for t, n in summary.messages.items())
    return (
        f"wrote {summary.path}: {summary.size_bytes / 1e6:.1f} MB in {summary.seconds:.2f} s; "
        f"messages: {topics}"
    )


def export_mcap(
    out: Annotated[Path, typer.Option(help="the MCAP file to write (replaced if it exists)")],
    dataset: Annotated[
        Path | None,
        typer.Argument(metavar="DATASET", help="a dataset folder (or give --run for a stored run)"),
    ] = None,
    run: Annotated[int | None, typer.Option(help="a run of the store, by id")] = None,
    result: Annotated[
        Path | None, typer.Option(help="a result JSON to draw with DATASET (stalkbot detect)")
    ] = None,
    result_frame: Annotated[
        int | None, typer.Option(help="the DATASET frame the result is in [the first]")
    ] = None,
    data: Data = None,
    compression: Compression = default(McapParams, "compression"),
) -> None:
    """Write a dataset or a stored run as MCAP for Foxglove: clouds, poses, stalks, readings.

    DATASET: its clouds and poses (and the joint states of a recording), with --result drawn
    in the frame of --result-frame. --run: a finished run of the store (--data), with its
    dataset or cloud, result, labels and penetrometer readings with their force traces. The
    file is written beside --out and renamed onto it at the end: a failure leaves nothing.
    """
    from pipeline.recorded.mcap_export import write_mcap
    from pipeline.results import DetectionResult
    from pipeline.twin.dataset import load_dataset

    if (dataset is None) == (run is None):
        fail("give a DATASET folder or --run ID (one of them)")
    params = build_model(McapParams, "export settings", compression=compression)
    # The SDK logs a failed write (with a traceback) before write_mcap says what failed in one
    # line; a command's output is that line.
    logging.getLogger("foxglove").setLevel(logging.CRITICAL)
    if run is None:
        if data is not None:
            fail("--data goes with --run (the store the run is in)")
        ds = load_dataset(dataset)  # type: ignore[arg-type]
        found = None if result is None else DetectionResult.read(result)
        summary = write_mcap(out, ds, found, result_frame=result_frame, params=params)
    else:
        from sqlmodel import Session

        from server.services.export.mcap_run import export_run_mcap

        if result is not None or result_frame is not None:
            fail("--result and --result-frame go with DATASET; a run brings its own result")
        settings, engine = open_store(data)
        try:
            with Session(engine) as session:
                summary = export_run_mcap(session, settings.data, run, out, params=params)
        finally:
            engine.dispose()
    print(_summary_line(summary))


def bench_mcap(
    frames: Annotated[int, typer.Option(help="frames of the twin s7 dataset", min=1)] = default(
        McapBenchParams, "frames"
    ),
    scale: Annotated[
        float, typer.Option(help="twin image scale (1 = full S7 resolution)")
    ] = default(McapBenchParams, "scale"),
    seed: Annotated[int, typer.Option(help="the dataset's seed")] = default(
        McapBenchParams, "seed"
    ),
    runs: Annotated[int, typer.Option(help="exports timed (median reported)", min=1)] = default(
        McapBenchParams, "runs"
    ),
    pipeline: Annotated[
        str, typer.Option(help="the run's pipeline: cylinder, stalks or grasp")
    ] = default(McapBenchParams, "pipeline"),
    compression: Compression = default(McapParams, "compression"),
    data_dir: Annotated[
        Path | None,
        typer.Option(help="keep/reuse the dataset and its result here (default: temp)"),
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="also write the figures as JSON")
    ] = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time the MCAP export of a twin s7 dataset with its run: median, min, max s, size (< 2 s).

    See :mod:`pipeline.recorded.mcap_bench`. The dataset is generated and the run made (the
    server's dataset run, :func:`server.services.tasks.detect_on_dataset`) once per --data-dir.
    """
    import json
    import tempfile

    from pipeline.cloud import atomic_write
    from pipeline.progress import CancelToken
    from pipeline.recorded.mcap_bench import bench_dataset, time_exports
    from pipeline.registry import PIPELINES
    from pipeline.results import DetectionResult
    from server.services.tasks import detect_on_dataset

    bench = build_model(McapBenchParams, "benchmark settings", frames=frames, scale=scale,
                        seed=seed, runs=runs, pipeline=pipeline)  # fmt: skip
    params = build_model(McapParams, "export settings", compression=compression)
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-mcap-") as tmp:
        root = data_dir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        ds = bench_dataset(root, bench)
        cached = root / f"{ds.root.name}-{bench.pipeline}-result.json"
        if cached.is_file():
            found = DetectionResult.read(cached)
        else:
            value = detect_on_dataset(
                bench.pipeline, PIPELINES[bench.pipeline].preset(), str(ds.root),
                str(Path(tmp) / "stitched.ply"), None,
                progress=lambda f, m: None, cancel=CancelToken(),
            )  # fmt: skip
            found = DetectionResult.model_validate(value["result"])
            found.write(cached)
        figures = time_exports(ds, found, bench.runs, params)
    figures |= {"seed": bench.seed, "scale": bench.scale, "pipeline": bench.pipeline}
    print(json.dumps(figures, indent=2))
    if json_out is not None:
        with atomic_write(json_out, "w") as f:
            f.write(json.dumps(figures, indent=2))  # type: ignore[arg-type]
    record_run("mcap", {**bench.model_dump(mode="json"), **params.model_dump(mode="json")},
               figures, ["median_s", "max_s", "size_mb"], record=record,
               records_dir=records_dir)  # fmt: skip
