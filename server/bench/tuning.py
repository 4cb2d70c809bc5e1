"""``stalkbot bench tune``: the time of a tuning study of pipeline B (issue 15's target: 20
trials on 6 labelled clouds within 10 minutes on the project's 2-core machine).

Twin flash scenes (``frames`` frames at image ``scale``, seeds ``first_seed``..) are generated,
stitched and put in a temporary store with accepted labels from their truth
(:func:`server.services.tuning.data.add_twin_clouds`); the study starts from the published
set and runs
as ``stalkbot tune`` runs it (:func:`server.services.tuning.data.tune_in_store`). Reported: the
study's minutes (trials and the held-out scoring; the scenes' generation is timed apart),
seconds per trial, the held-out F1 before and after, and the machine's load average
(``--record`` keeps them in BENCHMARKS.md).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from server.services.tuning.space import Engine


class TuneBenchParams(BaseModel):
    """What ``bench tune`` runs (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    clouds: int = Field(6, ge=2, le=50)
    trials: int = Field(20, ge=1, le=500)
    first_seed: int = Field(300, ge=0, description="twin flash seeds from here (not tuning's)")
    frames: int = Field(3, ge=1, le=10)
    scale: float = Field(0.25, gt=0.0, le=1.0)
    engine: Engine = "local"
    workers: int = Field(2, ge=1, le=64)
    seed: int = Field(0, ge=0)


def tune_bench(
    p: TuneBenchParams, cache: Path | None = None, *, log: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the benchmark; its figures."""
    from pipeline.stalks.params import StalkParams
    from server.services.tuning.data import add_twin_clouds, tune_in_store
    from server.services.tuning.space import TuneParams
    from server.settings import Settings
    from server.store.db import make_engine, migrate

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-tune-") as tmp:
        data = Path(tmp) / "data"
        settings = Settings(data=data)
        data.mkdir(parents=True)
        engine = make_engine(settings.database())
        try:
            migrate(engine)
            t0 = time.perf_counter()
            seeds = list(range(p.first_seed, p.first_seed + p.clouds))
            add_twin_clouds(engine, data, cache or Path(tmp) / "twin", seeds, frames=p.frames,
                            scale=p.scale, progress=log)  # fmt: skip
            prepare_s = time.perf_counter() - t0
            tune = TuneParams(pipeline="stalks", trials=p.trials, engine=p.engine,
                              workers=p.workers, seed=p.seed)  # fmt: skip
            t1 = time.perf_counter()
            _, summary = tune_in_store(engine, settings, tune, StalkParams.published(),
                                       "published", log=log)  # fmt: skip
            study_s = time.perf_counter() - t1
        finally:
            engine.dispose()
    per_trial = [r["seconds"] for r in summary["trial_log"] if r["seconds"] is not None]
    held = summary["held_out"]
    return {
        "clouds": p.clouds,
        "trials": summary["trials"],
        "engine": p.engine,
        "workers": p.workers if p.engine == "ray" else 1,
        "study_min": round(study_s / 60, 2),
        "trial_s_median": round(statistics.median(per_trial), 2) if per_trial else None,
        "trial_s_wall": round(study_s / max(1, summary["trials"]), 2),
        "prepare_s": round(prepare_s, 1),
        "held_out_f1_before": {k: round(v["score"], 3) for k, v in held["before"].items()},
        "held_out_f1_after": round(held["after"]["score"], 3),
        "best_train_f1": round(summary["best"]["score"], 3),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "target_met": study_s < 600,
    }
