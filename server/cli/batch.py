"""``stalkbot batch``: one pipeline over many dataset folders, every run stored, resumable; and
``stalkbot bench batch``.

The store is the server's (``--data``, or ``STALKBOT_DATA`` / ``DATABASE_URL``), so the runs
show in the console and the API. Progress (a bar and the time left) goes to stderr, the summary
(JSON) to stdout. The exit code is 0 when the batch ran, even if some datasets failed: the
summary's ``failed`` and ``failures`` say which and why. It is 1 for the user's own mistakes,
before anything runs: bad options, a parameter file the pipeline's model refuses, a Ray
address that does not answer.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.registry import PIPELINES
from pipeline.results import read_json
from server.bench.batch import BatchBenchParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import Data, build_model, default, fail, open_store
from server.services.batch.engines import EngineParams


class ProgressBar:
    """One line on stderr, rewritten in place: a bar, datasets ended and the time left."""

    width = 30
    """Characters of the bar."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.last = 0.0

    def __call__(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self.last < 0.1 and fraction < 1.0:
            return
        self.last = now
        filled = round(fraction * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {message}    ")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _overrides(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    values = read_json(path)
    if not isinstance(values, dict):
        fail(f"{path}: a parameter file is a JSON object of the pipeline's parameters")
    return values


def batch(
    datasets: Annotated[list[Path], typer.Argument(help="dataset folders (twin format)")],
    pipeline: Annotated[str, typer.Option(help=" or ".join(PIPELINES))],
    params: Annotated[
        Path | None, typer.Option(help="JSON file of parameters over the preset's")
    ] = None,
    preset: Annotated[
        str | None, typer.Option(help="named parameter set [the pipeline's default]")
    ] = None,
    engine: Annotated[str, typer.Option(help="local (process pool) or ray")] = default(
        EngineParams, "engine"
    ),
    address: Annotated[str | None, typer.Option(help="Ray cluster host:port [a local Ray]")] = None,
    workers: Annotated[int, typer.Option(help="datasets at a time")] = default(
        EngineParams, "workers"
    ),
    data: Data = None,
) -> None:
    """Run a pipeline over many datasets; store and score each run, resume where it stopped."""
    from pipeline.registry import pipeline_named
    from server.services.batch.runner import BatchInput, BatchSpec, run_batch
    from server.store.models import Job, JobStatus, utcnow

    # A bad parameter stops here, before anything; validated once, the spec carries them.
    values = pipeline_named(pipeline).params_with(preset, _overrides(params))
    engine_params = build_model(
        EngineParams, "engine options", engine=engine, address=address, workers=workers
    )
    spec = BatchSpec(pipeline=pipeline, preset=preset, params=values, engine=engine_params)  # type: ignore[arg-type]
    from sqlmodel import Session

    settings, db = open_store(data, create=True)
    inputs = [BatchInput(name=str(p), folder=p.resolve()) for p in datasets]
    from server.services.batch.engines import open_engine

    runner = open_engine(engine_params)  # an unreachable Ray fails here, before any row
    with Session(db) as session:
        job = Job(kind="batch", status=JobStatus.running, params=spec.model_dump(mode="json"),
                  started_at=utcnow())  # fmt: skip
        session.add(job)
        session.commit()
        job_id = int(job.id or 0)
    bar = ProgressBar()
    status, summary, error = JobStatus.failed, None, "interrupted"
    try:
        summary = run_batch(db, settings.data, inputs, spec, job_id=job_id, progress=bar,
                            engine=runner)  # fmt: skip
        status, error = JobStatus.done, None
    finally:
        bar.close()
        runner.close()
        with Session(db) as session:
            row = session.get(Job, job_id)
            if row is not None:
                row.status, row.result, row.error = status, summary, error
                row.finished_at, row.progress = utcnow(), 1.0 if summary else row.progress
                session.add(row)
                session.commit()
        db.dispose()
    print(json.dumps(summary, indent=2))


def bench_batch(
    datasets: Annotated[int, typer.Option(min=2, help="twin datasets per timed batch")] = default(
        BatchBenchParams, "datasets"
    ),
    scale: Annotated[float, typer.Option(help="twin image scale")] = default(
        BatchBenchParams, "scale"
    ),
    frames: Annotated[int, typer.Option(min=1, help="frames per twin dataset")] = default(
        BatchBenchParams, "frames"
    ),
    pipeline: Annotated[str, typer.Option(help="the pipeline timed")] = default(
        BatchBenchParams, "pipeline"
    ),
    cache: Annotated[
        Path | None, typer.Option(help="where the twin datasets are kept between runs")
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="also write the figures as JSON")
    ] = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time batches on local Ray (1 and 2 workers) and the process pool; print throughput."""
    from server.bench.batch import batch_bench

    values: dict[str, Any] = {"datasets": datasets, "scale": scale, "frames": frames,
                              "pipeline": pipeline}  # fmt: skip
    if cache is not None:
        values["cache"] = cache
    bp = build_model(BatchBenchParams, "benchmark settings", **values)
    figures = batch_bench(bp, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(figures, indent=2))
    if json_out is not None:
        json_out.write_text(json.dumps(figures, indent=2))
    runs = {f"{r['engine']}_{r['workers']}": r for r in figures["runs"]}
    record_run("batch", bp.model_dump(mode="json", exclude={"cache"}), {**figures, "runs": runs},
               [f"runs.{k}.throughput_per_s" for k in runs], record=record,
               records_dir=records_dir)  # fmt: skip
