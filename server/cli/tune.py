"""``stalkbot tune``: a pipeline's parameters tuned with Optuna on the store's labelled clouds;
``stalkbot bench tune``: how long a 20-trial study of pipeline B takes.

``tune`` reads the clouds of the store (``--data``, else ``STALKBOT_DATA`` / ``DATABASE_URL``)
that have accepted labels, holds a share of them out (``--held-out``), runs ``--trials``
trials from the starting parameters (``--params FILE``, else ``--set``, else the pipeline's
default set; for pipeline B start from ``--set published`` to tune the thesis's method) on the
rest, one at a time (``--engine local``) or ``--workers`` at once on a local Ray
(``--engine ray``), and scores the held-out clouds before and after (see
:mod:`server.services.tuning.study`). The study is kept beside the store (Optuna's storage) and as a
tune job of the store, which the console's review page shows. Each trial is a line on stderr; the
summary is JSON on stdout; ``--out`` writes the best parameters as the file ``stalkbot detect
... --params`` reads (and ``POST /api/runs`` takes as ``params``). A ``--params`` file the model
refuses (a value out of its bounds) stops the command before anything runs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.registry import PIPELINES
from server.bench.records import RECORDS_DIR
from server.bench.tuning import TuneBenchParams
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import Data, build_model, default, fail, open_store, read_model
from server.services.tuning.space import TuneParams


def start_params(pipeline: str, params_file: Path | None, set_name: str | None) -> tuple[Any, str]:
    """The starting parameters and their name: a parameter file of the pipeline's model (a
    one-line error if the model refuses it), else a named set (default: the pipeline's)."""
    from pipeline.registry import pipeline_named

    entry = pipeline_named(pipeline)
    if params_file is not None:
        model = entry.params_model
        return read_model(params_file, model, f"{pipeline} parameters"), params_file.name
    name = set_name or entry.default_set
    return entry.preset(name), name


def write_best(path: Path, pipeline: str, params: dict[str, Any]) -> None:
    """The best parameters as a parameter file, written atomically and read back (so the file
    is one ``--params`` takes)."""
    from pipeline.cloud import atomic_write
    from pipeline.registry import pipeline_named

    model = pipeline_named(pipeline).params_model
    text = model.model_validate(params).model_dump_json(indent=2)
    with atomic_write(path, "w") as f:
        f.write(text)  # type: ignore[arg-type]
    read_model(path, model, f"{pipeline} parameters")


def tune(
    pipeline: Annotated[str, typer.Option(help=" or ".join(PIPELINES))] = default(
        TuneParams, "pipeline"
    ),
    labels: Annotated[
        bool, typer.Option("--labels", help="tune on the store's clouds with accepted labels")
    ] = False,
    trials: Annotated[int, typer.Option(help="trials of the study")] = default(
        TuneParams, "trials"
    ),
    engine: Annotated[str, typer.Option(help="local (one at a time) or ray (in parallel)")] = (
        default(TuneParams, "engine")
    ),
    workers: Annotated[int, typer.Option(help="trials at once on the ray engine")] = default(
        TuneParams, "workers"
    ),
    metric: Annotated[
        str | None,
        typer.Option(help="f1 (A, B), grasp_precision, grasp_coverage or grasp_f1 (C)"),
    ] = default(TuneParams, "metric"),
    held_out: Annotated[float, typer.Option(help="share of the clouds kept out of the search")] = (
        default(TuneParams, "held_out")
    ),
    seed: Annotated[int, typer.Option(help="seeds the held-out split and the sampler")] = default(
        TuneParams, "seed"
    ),
    fields: Annotated[
        str | None, typer.Option(help="comma-separated fields to search (default: the pipeline's)")
    ] = None,
    spread: Annotated[float, typer.Option(help="search start/spread .. start*spread")] = default(
        TuneParams, "spread"
    ),
    trial_timeout: Annotated[float, typer.Option(help="seconds a trial may take")] = default(
        TuneParams, "trial_timeout_s"
    ),
    params: Annotated[
        Path | None, typer.Option("--params", help="starting parameters (JSON of the model)")
    ] = None,
    set_name: Annotated[
        str | None, typer.Option("--set", help="starting parameter set (default: the pipeline's)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="write the best parameters here")] = None,
    cloud: Annotated[
        list[int] | None, typer.Option(help="only this labelled cloud (repeat the option)")
    ] = None,
    data: Data = None,
) -> None:
    """Tune a pipeline's parameters on the labelled clouds (Optuna); write the best set."""
    from server.services.tuning.data import tune_in_store

    settings_in = {"pipeline": pipeline, "trials": trials, "engine": engine, "workers": workers,
                   "metric": metric, "held_out": held_out, "seed": seed, "spread": spread,
                   "trial_timeout_s": trial_timeout,
                   "fields": None if fields is None else [f.strip() for f in fields.split(",")],
                   }  # fmt: skip
    t = build_model(TuneParams, "tuning settings", **settings_in)
    if not labels:
        fail("give --labels: tune takes the store's clouds whose labels are accepted")
    # Everything the user gave is checked before the store is opened or a cloud is read.
    start, start_name = start_params(t.pipeline, params, set_name)
    if out is not None and not out.parent.is_dir():
        fail(f"--out: folder {out.parent} does not exist")
    from server.services.tuning.space import search_space

    search_space(start, t.pipeline, t.fields, t.spread)
    settings, store = open_store(data)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    job_id, summary = tune_in_store(store, settings, t, start, start_name, cloud_ids=cloud,
                                    log=log)  # fmt: skip
    if out is not None:
        write_best(out, t.pipeline, summary["best"]["params"])
    print(json.dumps(brief(job_id, summary, out)))


def brief(job_id: int, summary: dict[str, Any], out: Path | None) -> dict[str, Any]:
    """What ``tune`` prints: the job, the split, the best trial and the held-out scores."""
    held, log = summary["held_out"], summary["trial_log"]
    refused = sum(1 for r in log if (r["error"] or "").startswith("refused"))
    return {
        "job_id": job_id,
        "study": summary["study_name"],
        "pipeline": summary["pipeline"],
        "metric": summary["metric"],
        "trials": summary["trials"],
        # Refused: values the model took apart (drawn again); failed: a trial that stopped.
        "refused_draws": refused,
        "failed_trials": sum(1 for r in log if r["state"] != "complete") - refused,
        "train_cloud_ids": summary["train_cloud_ids"],
        "held_out_cloud_ids": summary["held_out_cloud_ids"],
        "best_trial": summary["best"]["trial"],
        "best_train_score": summary["best"]["score"],
        "best_values": summary["best"]["values"],
        "held_out_before": {k: v["score"] for k, v in held["before"].items()},
        "held_out_after": held["after"]["score"],
        "seconds": round(summary["seconds"], 1),
        "out": None if out is None else str(out),
    }


def bench_tune(
    clouds: Annotated[int, typer.Option(help="labelled twin clouds")] = default(
        TuneBenchParams, "clouds"
    ),
    trials: Annotated[int, typer.Option(help="trials of the study")] = default(
        TuneBenchParams, "trials"
    ),
    first_seed: Annotated[int, typer.Option(help="twin flash seed of the first cloud")] = default(
        TuneBenchParams, "first_seed"
    ),
    frames: Annotated[int, typer.Option(help="frames stitched into each cloud")] = default(
        TuneBenchParams, "frames"
    ),
    scale: Annotated[float, typer.Option(help="twin image scale")] = default(
        TuneBenchParams, "scale"
    ),
    engine: Annotated[str, typer.Option(help="local or ray")] = default(TuneBenchParams, "engine"),
    workers: Annotated[int, typer.Option(help="trials at once on ray")] = default(
        TuneBenchParams, "workers"
    ),
    cache: Annotated[
        Path | None, typer.Option(help="keep the generated twin scenes here (default: temporary)")
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the figures")] = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time a tuning study of pipeline B on labelled twin clouds; print minutes and s/trial."""
    from server.bench.tuning import tune_bench

    p = build_model(TuneBenchParams, "benchmark settings", clouds=clouds, trials=trials,
                    first_seed=first_seed, frames=frames, scale=scale, engine=engine,
                    workers=workers)  # fmt: skip
    figures = tune_bench(p, cache, log=lambda m: print(m, file=sys.stderr, flush=True))
    if json_out is not None:
        from pipeline.cloud import atomic_write

        with atomic_write(json_out, "w") as f:
            f.write(json.dumps(figures, indent=2))  # type: ignore[arg-type]
    print(json.dumps(figures))
    record_run("tune", p.model_dump(mode="json"), figures,
               ["study_min", "trial_s_median", "trial_s_wall"], record=record,
               records_dir=records_dir)  # fmt: skip
