"""A tuning study: the held-out split, the trials, the trial log, the held-out scores.

:func:`run_study` splits the labelled clouds once (seeded) into training and held-out clouds;
only the training ones are ever passed to a trial, and each trial records the cloud ids it ran
on (its ``cloud_ids`` in the trial log and in the Optuna trial's user attributes), so a reader
can check that no held-out cloud was seen. The first trial is the starting parameters
(enqueued), then Optuna's TPE sampler (seeded) proposes the rest; values the model refuses
together (alpha above beta) are logged as a failed trial and drawn again. A trial runs the
pipeline on each training cloud and scores it against the cloud's accepted labels with the
review's matching rule (:func:`pipeline.evaluate.match_stalks`; counts add up over clouds, so
F1 is over every labelled stalk, not a mean of per-cloud F1s). After the study, the held-out
clouds are scored with the starting parameters, the pipeline's named sets, and the best
trial's parameters.

Engines: ``local`` runs one trial at a time in this process; ``ray`` asks Optuna for
``workers`` trials, evaluates them at once as Ray tasks on a local Ray (one CPU each), and
tells the results back, batch after batch. Only this process talks to the Optuna storage.

Storage (:func:`study_storage`): Optuna keeps its own tables and its own Alembic revision in a
table called ``alembic_version``, the name the store's migrations use, so the two cannot share
a schema: on PostgreSQL the study lives in the same database in a schema ``optuna``; on SQLite
in a file beside the store's (``stalkbot-optuna.db``). The summary (held-out scores, best set,
trial log) is also the tune job's result in the store itself.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from pipeline.errors import Cancelled, StalkbotError
from pipeline.evaluate import Scores, Truth, match_stalks, score_grasp_points
from pipeline.progress import CancelToken, check
from pipeline.registry import PIPELINES
from pipeline.results import Vec3
from server.services.tuning.space import TuneParams, search_space, start_values, with_values

MAX_REDRAWS = 5
"""Draws a study may make per trial of values its model refuses before it gives up."""
OPTUNA_SCHEMA = "optuna"
"""The PostgreSQL schema of Optuna's tables (module docstring)."""


class TuneCloud(BaseModel):
    """A labelled cloud: its store id, file, vertical and accepted labels as truth."""

    id: int
    path: str
    up: Vec3
    truth: Truth


def split_clouds(
    clouds: list[TuneCloud], held_out: float, seed: int
) -> tuple[list[TuneCloud], list[TuneCloud]]:
    """(training, held-out): ``held_out`` of the clouds (rounded, at least one) drawn with
    ``seed``, in id order; at least one cloud must remain for training."""
    if len(clouds) < 2:
        raise StalkbotError(
            f"tuning needs at least 2 clouds with accepted labels (one to hold out); the store "
            f"has {len(clouds)}"
        )
    ordered = sorted(clouds, key=lambda c: c.id)
    n_held = min(len(ordered) - 1, max(1, round(held_out * len(ordered))))
    pick = set(np.random.default_rng(seed).choice(len(ordered), size=n_held, replace=False))
    train = [c for i, c in enumerate(ordered) if i not in pick]
    held = [c for i, c in enumerate(ordered) if i in pick]
    return train, held


class _Deadline:
    """A cancel flag that is set once ``timeout_s`` have passed (or the outer one is): the
    pipelines check their token between steps, so a trial past its time stops there."""

    def __init__(self, timeout_s: float, outer: CancelToken | None) -> None:
        self.deadline = time.monotonic() + timeout_s
        self.outer = outer

    def set(self) -> None:
        self.deadline = -math.inf

    def is_set(self) -> bool:
        late = time.monotonic() > self.deadline
        return late or (self.outer is not None and self.outer.cancelled)


_CLOUDS: dict[str, Any] = {}
"""Clouds read by this process, by path: every trial runs on the same few."""


def _cloud(path: str) -> Any:
    from pipeline.cloud import read_cloud

    if path not in _CLOUDS:
        _CLOUDS[path] = read_cloud(path)
    return _CLOUDS[path]


def score(
    pipeline: str, metric: str, params: BaseModel, clouds: list[TuneCloud],
    cancel: CancelToken | None = None,
) -> dict[str, Any]:  # fmt: skip
    """``params`` on ``clouds`` against their labels: ``{"score": metric value, "stalks":
    summed counts and P/R/F1, "grasp": precision and coverage (a pipeline scored by its grasp
    points)}``. Each cloud is run as a server run on a stored cloud is."""
    entry = PIPELINES[pipeline]
    total = Scores.from_counts(0, 0, 0)
    correct = points = covered = required = 0
    for c in clouds:
        check(cancel)
        result = entry.run(_cloud(c.path), params, up=c.up, cancel=cancel or CancelToken())
        total = total + match_stalks(result.stalks, c.truth).scores
        if entry.scores_grasp_points:
            g = score_grasp_points(result.grasp_points, c.truth)
            correct, points = correct + g.correct, points + g.correct + g.wrong
            covered, required = covered + len(g.covered_truth_ids), required + len(c.truth.stalks)
    out: dict[str, Any] = {"stalks": total.model_dump()}
    value = total.f1
    if entry.scores_grasp_points:
        precision = correct / points if points else 0.0
        coverage = covered / required if required else 1.0
        both = 2 * precision * coverage / (precision + coverage) if precision + coverage else 0.0
        out["grasp"] = {"precision": precision, "coverage": coverage, "f1": both,
                        "points": points}  # fmt: skip
        value = {"grasp_precision": precision, "grasp_coverage": coverage}.get(metric, both)
    out["score"] = value
    return out


def evaluate_trial(
    pipeline: str, metric: str, model: dict[str, Any], start: dict[str, Any],
    values: dict[str, Any], clouds: list[dict[str, Any]], timeout_s: float,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One trial (a plain function of plain data, so a Ray task can run it): the start with
    ``values`` on the training ``clouds``; ``{"score"...}`` or ``{"error": why}``. ``cancel``
    (the job's, on the local engine) stops it and is raised."""
    from importlib import import_module

    module, name = model["module"], model["name"]
    cls = getattr(import_module(module), name)
    t0 = time.perf_counter()
    try:
        params = with_values(cls.model_validate(start), values)
        scored = score(
            pipeline, metric, params, [TuneCloud.model_validate(c) for c in clouds],
            CancelToken(_Deadline(timeout_s, cancel)),
        )  # fmt: skip
    except Cancelled:
        if cancel is not None and cancel.cancelled:
            raise
        return {"error": f"stopped after {timeout_s:g} s", "seconds": time.perf_counter() - t0}
    except Exception as exc:  # a value that breaks a step fails its trial, not the study
        return {"error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}
    return {**scored, "seconds": time.perf_counter() - t0}


def study_storage(database_url: str) -> Any:
    """The Optuna storage beside the store at ``database_url`` (module docstring)."""
    import optuna
    from sqlalchemy.engine import make_url

    url = make_url(database_url)
    if url.get_backend_name() == "sqlite":
        if not url.database or url.database == ":memory:":
            return optuna.storages.InMemoryStorage()
        path = Path(url.database).with_name("stalkbot-optuna.db")
        return optuna.storages.RDBStorage(
            f"sqlite:///{path}", engine_kwargs={"connect_args": {"timeout": 30}}
        )
    if url.get_backend_name() == "postgresql":
        from sqlalchemy import create_engine, text
        from sqlalchemy.pool import NullPool

        engine = create_engine(url, poolclass=NullPool)
        try:
            with engine.begin() as conn:
                conn.execute(text(f"CREATE SCHEMA IF NOT EXISTS {OPTUNA_SCHEMA}"))
        finally:
            engine.dispose()
        options = {"connect_args": {"options": f"-csearch_path={OPTUNA_SCHEMA}"}}
        return optuna.storages.RDBStorage(url.render_as_string(False), engine_kwargs=options)
    raise StalkbotError(f"tuning keeps its studies in SQLite or PostgreSQL, not {url.drivername}")


def trial_log(study: Any) -> list[dict[str, Any]]:
    """Every trial of ``study``: number, state, score, searched values, the cloud ids it ran
    on, seconds, and why it failed."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        rows.append({
            "number": t.number,
            "state": t.state.name.lower(),
            "score": t.value,
            "values": dict(t.params),
            "cloud_ids": list(t.user_attrs.get("cloud_ids", [])),
            "seconds": t.user_attrs.get("seconds"),
            "error": t.user_attrs.get("error"),
        })  # fmt: skip
    return rows


Log = Callable[[str], None]


def run_study(
    tune: TuneParams,
    start: BaseModel,
    clouds: list[TuneCloud],
    storage: Any,
    study_name: str,
    *,
    start_name: str = "start",
    log: Log | None = None,
    progress: Callable[[float, str], None] | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:
    """Run the study (module docstring); its summary: split, search space, best trial and
    parameters, held-out scores before and after, trial log."""
    import optuna

    from pipeline.progress import report

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the trial lines are ours
    t_start = time.perf_counter()
    pipeline, metric = tune.pipeline, tune.scored_by()
    space = search_space(start, pipeline, tune.fields, tune.spread)
    train, held = split_clouds(clouds, tune.held_out, tune.seed)
    dists = {d.path: d.distribution() for d in space}
    sampler = optuna.samplers.TPESampler(
        seed=tune.seed, n_startup_trials=min(tune.startup_trials, tune.trials)
    )
    study = optuna.create_study(
        storage=storage, study_name=study_name, direction="maximize", sampler=sampler
    )
    for key, value in (("pipeline", pipeline), ("metric", metric),
                       ("train_cloud_ids", [c.id for c in train]),
                       ("held_out_cloud_ids", [c.id for c in held]),
                       ("start", start.model_dump(mode="json"))):  # fmt: skip
        study.set_user_attr(key, value)
    study.enqueue_trial(start_values(start, space))
    model = {"module": type(start).__module__, "name": type(start).__name__}
    start_json = start.model_dump(mode="json")
    train_json = [c.model_dump(mode="json") for c in train]
    ids = [c.id for c in train]

    evaluated = [0]

    def told(trial: Any, outcome: dict[str, Any], counted: bool = True) -> None:
        trial.set_user_attr("cloud_ids", ids if counted else [])  # a refused one ran on none
        trial.set_user_attr("seconds", outcome.get("seconds"))
        if "error" in outcome:
            trial.set_user_attr("error", outcome["error"])
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        else:
            trial.set_user_attr("stalks", outcome["stalks"])
            study.tell(trial, outcome["score"])
        evaluated[0] += counted
        best = _best_value(study)
        line = f"trial {trial.number}: " + (
            f"failed ({outcome['error']})" if "error" in outcome else f"{outcome['score']:.4f}"
        ) + f" in {outcome.get('seconds', 0):.1f} s; best {best}"  # fmt: skip
        if log is not None:
            log(line)
        report(progress, 0.9 * evaluated[0] / tune.trials, line)

    def run_local(trial: Any) -> dict[str, Any]:
        return evaluate_trial(pipeline, metric, model, start_json, trial.params, train_json,
                              tune.trial_timeout_s, cancel)  # fmt: skip

    redraws = [0]

    def ask() -> Any:
        """A trial whose values the model takes: a combination it refuses (alpha above beta
        ...) is logged as failed and drawn again, not counted against ``trials``."""
        while True:
            trial = study.ask(dists)
            try:
                with_values(start, trial.params)
                return trial
            except StalkbotError as exc:
                redraws[0] += 1
                if redraws[0] > MAX_REDRAWS * tune.trials:
                    raise StalkbotError(f"the model refuses the values drawn: {exc}") from exc
                told(trial, {"error": f"refused: {exc}", "seconds": 0.0}, counted=False)

    if tune.engine == "local":
        for _ in range(tune.trials):
            check(cancel)
            trial = ask()
            told(trial, run_local(trial))
    else:
        args = (pipeline, metric, model, start_json, train_json, tune.trial_timeout_s)
        _run_ray(ask, tune, told, cancel, args)

    finished = [t for t in study.get_trials(deepcopy=False) if t.value is not None]
    if not finished:
        raise StalkbotError("no trial finished; see the trial log's errors")
    best_trial = study.best_trial
    best = with_values(start, best_trial.params)
    report(progress, 0.92, "scoring the held-out clouds")
    before = {start_name: score(pipeline, metric, start, held, cancel)}
    entry = PIPELINES[pipeline]
    for name in entry.reference_sets:  # the named sets, to compare against
        if name != start_name:
            before[name] = score(pipeline, metric, entry.preset(name), held, cancel)
    after = score(pipeline, metric, best, held, cancel)
    summary = {
        "study_name": study_name,
        "pipeline": pipeline,
        "metric": metric,
        "engine": tune.engine,
        "trials": evaluated[0],
        "train_cloud_ids": ids,
        "held_out_cloud_ids": [c.id for c in held],
        "space": [d.describe() for d in space],
        "start": start_name,
        "best": {"trial": best_trial.number, "score": best_trial.value,
                 "values": dict(best_trial.params), "params": best.model_dump(mode="json")},
        "held_out": {"before": before, "after": after},
        "trial_log": trial_log(study),
        "seconds": time.perf_counter() - t_start,
    }  # fmt: skip
    study.set_user_attr("held_out", summary["held_out"])
    report(progress, 1.0, "done")
    return summary


def _best_value(study: Any) -> str:
    values = [t.value for t in study.get_trials(deepcopy=False) if t.value is not None]
    return f"{max(values):.4f}" if values else "none yet"


def _run_ray(
    ask: Callable[[], Any], tune: TuneParams,
    told: Callable[[Any, dict[str, Any]], None], cancel: CancelToken | None,
    args: tuple[Any, ...],
) -> None:  # fmt: skip
    """The trials in batches of ``tune.workers`` Ray tasks on a local Ray."""
    try:
        import ray
    except ImportError as exc:
        raise StalkbotError("the ray engine needs Ray: pip install 'ray>=2.40'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=tune.workers, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)  # fmt: skip
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(evaluate_trial)
        shared = ray.put(args[4])  # the training clouds' records, once for every task
        left = tune.trials
        while left > 0:
            check(cancel)
            batch = [ask() for _ in range(min(tune.workers, left))]
            refs = [remote.remote(*args[:3], args[3], t.params, shared, args[5]) for t in batch]
            for trial, ref in zip(batch, refs, strict=True):
                try:
                    # The task stops itself at its deadline; this is the backstop.
                    outcome = ray.get(ref, timeout=tune.trial_timeout_s * 1.5 + 60)
                except ray.exceptions.GetTimeoutError:
                    ray.cancel(ref, force=True)
                    outcome = {"error": f"no answer after {tune.trial_timeout_s:g} s"}
                told(trial, outcome)
            left -= len(batch)
    finally:
        if started:
            ray.shutdown()
