"""``stalkbot bench batch``: the batch runner's throughput on each engine, and its overhead.

``datasets`` small twin datasets (generated once into ``cache``) are run as one batch on each
engine in turn: a local Ray of 1 worker, of 2 workers, and the local process pool of 1 and 2,
each into a fresh store (so nothing is skipped) with its workers warmed up first (Ray's start
and the workers' imports are not the batch's). Figures: throughput (datasets/s) and Ray's
speed-up from 1 to 2 workers; the runner's overhead per dataset, ``(wall x workers - the sum of
the pipelines' own seconds) / datasets``, as a share of a pipeline's mean time (the time the
runner adds around each run: shipping the files, unpacking, the dataset's record, the store's
writes, scoring), and the same without the batch's tail (from each worker's last dataset to
the batch's end: with more workers than datasets left, one waits); and the load average,
since other work on the machine moves all of them.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from pipeline.registry import PIPELINES
from pipeline.results import PipelineName


class BatchBenchParams(BaseModel):
    """The batch benchmark's datasets and which engines it times."""

    datasets: int = Field(default=12, ge=2, le=100)
    scale: float = Field(default=0.25, gt=0.0, le=1.0)
    frames: int = Field(default=2, ge=1, le=20)
    pipeline: PipelineName = "stalks"
    seed: int = Field(default=0, ge=0)
    cache: Path = Field(default_factory=lambda: Path(tempfile.gettempdir()) / "stalkbot-batch")
    engines: list[tuple[str, int]] = Field(
        default_factory=lambda: [("ray", 1), ("ray", 2), ("local", 1), ("local", 2)]
    )


def bench_datasets(p: BatchBenchParams) -> list[Path]:
    """The benchmark's twin datasets, generated into ``p.cache`` unless there already."""
    from pipeline.twin.generate import generate_dataset

    profile = PIPELINES[p.pipeline].twin_profile
    p.cache.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(p.datasets):
        folder = p.cache / f"{profile}_seed{p.seed + k}_frames{p.frames}_scale{p.scale:g}"
        if not (folder / "manifest.json").is_file():
            generate_dataset(folder, profile, p.seed + k, frames=p.frames, scale=p.scale,
                             stereo=False)  # fmt: skip
        out.append(folder)
    return out


def time_batch(folders: list[Path], pipeline: str, engine: str, workers: int) -> dict[str, Any]:
    """One batch of ``folders`` on a warmed-up engine, into a fresh store; its figures."""
    from server.services.batch.engines import EngineParams, open_engine
    from server.services.batch.runner import BatchInput, BatchSpec, run_batch
    from server.services.workers import WORKER_MODULES
    from server.store.db import make_engine, migrate

    spec = BatchSpec(pipeline=pipeline, params=PIPELINES[pipeline].preset(),
                     engine=EngineParams(engine=engine, workers=workers))  # type: ignore[arg-type]  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-batch-") as tmp:
        data = Path(tmp)
        db = make_engine(f"sqlite:///{data / 'stalkbot.db'}")
        migrate(db)
        t0 = time.perf_counter()
        with open_engine(spec.engine) as runner:
            started = time.perf_counter() - t0
            runner.warm_up([*WORKER_MODULES, "server.services.batch.task", "server.services.tasks"])
            warm = time.perf_counter() - t0 - started
            inputs = [BatchInput(str(f), folder=f) for f in folders]
            summary = run_batch(db, data, inputs, spec, engine=runner)
        db.dispose()
    wall, pipe = summary["seconds"], summary["pipeline_seconds"]
    n = summary["done"]
    overhead = (wall * workers - pipe) / n if n else float("nan")
    # The same without the batch's tail: a worker that has no dataset left waits for the
    # others' last ones (at most a pipeline's time each, however long the batch).
    last: dict[str, float] = {}
    for item in summary["items"]:
        if item["worker"] is not None:
            last[item["worker"]] = max(last.get(item["worker"], 0.0), item["ended_s"])
    busy = sum(last.values()) + wall * (workers - len(last))
    steady = (busy - pipe) / n if n else float("nan")
    return {
        "engine": engine,
        "workers": workers,
        "done": n,
        "failed": summary["failed"],
        "start_s": round(started, 2),
        "warm_up_s": round(warm, 2),
        "wall_s": round(wall, 3),
        "pipeline_mean_s": round(pipe / n, 3) if n else None,
        "throughput_per_s": round(n / wall, 3),
        "overhead_per_dataset_s": round(overhead, 4),
        "overhead_pct": round(100 * overhead / (pipe / n), 2) if n else None,
        "overhead_without_tail_pct": round(100 * steady / (pipe / n), 2) if n else None,
    }


def batch_bench(p: BatchBenchParams, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Every engine's figures (module docstring)."""
    folders = bench_datasets(p)
    load_before = os.getloadavg()
    rows = []
    for engine, workers in p.engines:
        log(f"timing {engine} with {workers} worker(s) on {len(folders)} datasets")
        rows.append(time_batch(folders, p.pipeline, engine, workers))
        log(f"  {rows[-1]}")
    by = {(r["engine"], r["workers"]): r for r in rows}
    figures: dict[str, Any] = {
        "pipeline": p.pipeline,
        "datasets": len(folders),
        "cpus": os.cpu_count(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "runs": rows,
    }
    if ("ray", 1) in by and ("ray", 2) in by:
        figures["ray_speedup_2_over_1"] = round(
            by[("ray", 2)]["throughput_per_s"] / by[("ray", 1)]["throughput_per_s"], 3
        )
    if ("local", 1) in by and ("local", 2) in by:
        figures["local_speedup_2_over_1"] = round(
            by[("local", 2)]["throughput_per_s"] / by[("local", 1)]["throughput_per_s"], 3
        )
    return figures
