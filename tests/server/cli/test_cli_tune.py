"""``stalkbot tune`` end to end (subprocess) on twin clouds in a store with accepted labels from
their truth: the study improves the held-out F1 over the published parameters it starts from,
no trial ever ran on a held-out cloud (the trial log in the job's result and in the Optuna
study), the best set is a file ``detect stalks --params`` reads, and a start file outside the
model's bounds is refused before anything runs. The search space and the held-out split are
also checked in-process.

The setup is chosen so the improvement is the search's, not luck: on the twin, the published
set's fixed-fraction thresholds let far-row and leaf clutter through (precision about 0.4 against
labels of the imaged row), and raising them (lower noise and hotspot factors) lifts the F1 of
every scene (measured: seeds 300-302 from 0.38-0.52 to 0.58-0.74 at hotspot 3000, noise
4000-6000); the study searches those two factors, seeded, and half the clouds are held out
(sampler seeds 0 and 1 gave held-out F1 0.505 to 0.567 and 0.490 to 0.531).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from sqlmodel import Session, select

from pipeline.errors import StalkbotError
from pipeline.evaluate import Truth
from pipeline.results import DetectionResult
from pipeline.stalks.params import StalkParams
from server.services.tuning.data import add_twin_clouds
from server.services.tuning.space import search_space, start_values, with_values
from server.services.tuning.study import TuneCloud, split_clouds, study_storage
from server.settings import Settings
from server.store.db import make_engine, migrate
from server.store.models import Cloud, Job

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
SEEDS = [300, 301, 302, 303]
FIELDS = "slices.noise_factor,slices.hotspot_factor"


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*STALKBOT, *args], capture_output=True, text=True, timeout=600,
                          check=False)  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store of four stitched twin flash clouds (3 frames at image scale 0.25) with accepted
    labels from their truth."""
    data = tmp_path_factory.mktemp("tune") / "data"
    data.mkdir()
    engine = make_engine(Settings(data=data).database())
    try:
        migrate(engine)
        add_twin_clouds(engine, data, data.parent / "twin", SEEDS, frames=3, scale=0.25)
    finally:
        engine.dispose()
    return data


def _tune_jobs(data: Path) -> list[Job]:
    engine = make_engine(Settings(data=data).database())
    try:
        with Session(engine) as s:
            return list(s.exec(select(Job).where(Job.kind == "tune")).all())
    finally:
        engine.dispose()


def test_the_search_space_comes_from_the_model() -> None:
    start = StalkParams.published()
    space = {d.path: d for d in search_space(start, "stalks", None, 3.0)}
    cone = space["cone_angle_rad"]  # Field(gt=0, lt=1.5): 0.2 / 3 .. 0.2 * 3, on a log scale
    assert cone.kind == "float" and cone.log
    assert (cone.low, cone.high) == pytest.approx((0.2 / 3, 0.6))
    inliers = space["min_inliers"]  # ge=2 below; above, no more than the 6 slices
    assert (inliers.kind, inliers.low, inliers.high) == ("int", 2, 6)
    assert space["msac"].choices == (False, True)
    assert space["slices.centroid"].choices == ("mean", "peak")
    assert {"slices.noise_factor", "slices.hotspot_factor"} <= set(space)  # cloud_size mode
    values = start_values(start, list(space.values()))
    assert with_values(start, values) == start  # the first trial is the start itself
    narrow = search_space(start, "stalks", ["cone_angle_rad"], 100.0)[0]
    assert narrow.high < 1.5  # never past the model's bound
    for fields, why in ((["dedupe_m"], "off"), (["slices.nope"], "no field"),
                        (["ground"], "not a number")):  # fmt: skip
        with pytest.raises(StalkbotError, match=why):
            search_space(start, "stalks", fields, 3.0)
    with pytest.raises(StalkbotError, match="must not exceed"):
        with_values(start, {"slices.hotspot_factor": 20000.0})


def test_the_held_out_clouds_are_drawn_once_and_kept_apart() -> None:
    clouds = [TuneCloud(id=i, path="x", up=(0, 0, 1), truth=Truth()) for i in (5, 2, 9, 4, 7)]
    train, held = split_clouds(clouds, 1 / 3, seed=3)
    assert len(held) == 2 and len(train) == 3
    assert not {c.id for c in train} & {c.id for c in held}
    assert split_clouds(list(reversed(clouds)), 1 / 3, seed=3) == (train, held)
    assert len(split_clouds(clouds[:2], 0.9, seed=0)[0]) == 1  # one always stays to train on
    with pytest.raises(StalkbotError, match="at least 2 clouds"):
        split_clouds(clouds[:1], 0.5, seed=0)


def test_a_start_file_outside_the_model_is_refused_before_anything_runs(
    store: Path, tmp_path: Path
) -> None:
    before = len(_tune_jobs(store))
    bad = tmp_path / "start.json"
    bad.write_text(json.dumps({"cone_angle_rad": 2.0}))
    r = run("tune", "--pipeline", "stalks", "--labels", "--params", str(bad), "--data", str(store))
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not stalks parameters" in lines[0]
    assert "cone_angle_rad" in lines[0], lines
    assert not r.stdout
    assert len(_tune_jobs(store)) == before  # no job, no study: nothing ran
    r = run("tune", "--pipeline", "stalks", "--labels", "--fields", "slices.nope", "--data",
            str(store))  # fmt: skip
    assert r.returncode == 1 and "has no field 'nope'" in r.stderr, r.stderr
    r = run("tune", "--pipeline", "stalks", "--labels", "--trials", "501", "--data", str(store))
    assert r.returncode == 1 and "--trials" in r.stderr, r.stderr


@pytest.mark.slow
def test_tuning_improves_held_out_f1_and_no_trial_sees_a_held_out_cloud(
    store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "best.json"
    r = run("tune", "--pipeline", "stalks", "--labels", "--trials", "8", "--set", "published",
            "--fields", FIELDS, "--held-out", "0.5", "--seed", "0", "--out", str(out),
            "--data", str(store))  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["trials"] == 8
    assert sum(line.startswith("trial ") for line in r.stderr.splitlines()) >= 8
    before, after = summary["held_out_before"], summary["held_out_after"]
    assert after > before["published"] + 0.03, summary

    # The trial log in the store's job and in the Optuna study: no held-out cloud in any trial.
    (job,) = [j for j in _tune_jobs(store) if j.id == summary["job_id"]]
    assert job.status == "done" and job.result is not None
    held = set(job.result["held_out_cloud_ids"])
    train = set(job.result["train_cloud_ids"])
    assert len(held) == 2 and len(train) == 2 and not held & train
    log = job.result["trial_log"]
    assert sum(row["state"] == "complete" for row in log) == 8
    for row in log:
        assert not held & set(row["cloud_ids"]), row
        if row["state"] == "complete":
            assert set(row["cloud_ids"]) == train
    study = optuna.load_study(
        study_name=summary["study"], storage=study_storage(Settings(data=store).database())
    )
    assert len(study.trials) == len(log)
    assert study.user_attrs["held_out_cloud_ids"] == sorted(held)
    for t in study.trials:
        assert not held & set(t.user_attrs.get("cloud_ids", []))
    assert study.best_value == pytest.approx(job.result["best"]["score"])

    # The best set is a parameter file detect stalks reads: run it on a held-out cloud.
    best = StalkParams.model_validate_json(out.read_text())
    assert best.model_dump(mode="json") == job.result["best"]["params"]
    engine = make_engine(Settings(data=store).database())
    with Session(engine) as s:
        cloud = s.get(Cloud, sorted(held)[0])
        assert cloud is not None
        path = store / cloud.path
    engine.dispose()
    result = tmp_path / "result.json"
    r = run("detect", "stalks", str(path), "--json", str(result), "--params", str(out),
            "--up", "0,-1,0")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert DetectionResult.read(result).stalks
