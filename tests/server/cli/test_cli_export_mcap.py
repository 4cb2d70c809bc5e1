"""``stalkbot export mcap`` and ``stalkbot bench mcap`` through the command: a dataset with a
result JSON, a stored run (its dataset, result, labels in their frames, readings with their
force traces at the times taken) read back with the ``mcap`` reader, and a one-line error with
exit code 1 and no file for every kind of bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from mcap_support import cloud_points, make_dataset, read_back
from sqlmodel import Session

from pipeline.results import DetectionResult, GraspPoint, Stalk
from server.settings import Settings
from server.store.db import make_engine, migrate
from server.store.models import (
    Cloud,
    Dataset,
    Job,
    JobStatus,
    Label,
    LabelStatus,
    Reading,
    ReadingSource,
    Run,
)

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
TAKEN = datetime(2026, 6, 1, 10, 30, tzinfo=UTC)
RESULT = DetectionResult(
    pipeline="grasp",
    stalks=[Stalk(base=(0.0, 0.3, 1.0), top=(0.0, -0.4, 1.0), radius=0.006)],
    grasp_points=[GraspPoint(position=(0.0, 0.0, 1.0), stalk=0, reachable=True)],
    target=0,
)


def run(*args: object) -> subprocess.CompletedProcess[str]:
    # the store is --data's alone, whatever the environment running the tests says
    env = {k: v for k, v in os.environ.items() if "DATABASE_URL" not in k}
    env = {k: v for k, v in env.items() if not k.startswith("STALKBOT_")}
    return subprocess.run(
        [*STALKBOT, *map(str, args)], capture_output=True, text=True, timeout=300, env=env
    )


def assert_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert needle in lines[0], lines[0]


def _ns(t: datetime) -> int:
    return round(t.timestamp() * 1e9)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A store with a dataset of three frames, a finished run on it, labels on two frames'
    clouds (one rejected), a reading with a force trace of a label, and one the robot took of
    the run's grasp point without a label; the ids by name."""
    data = tmp_path_factory.mktemp("data")
    ds = make_dataset(data / "datasets" / "rec", stamps=False, joints=False)
    engine = make_engine(Settings(data=data).database())
    migrate(engine)
    with Session(engine, expire_on_commit=False) as s:
        row = Dataset(name="rec", kind="ingest", path="datasets/rec", profile="recorded",
                      frames=3, manifest_sha256="0" * 64)  # fmt: skip
        s.add(row)
        s.flush()
        clouds = []
        for f in ds.frames:
            cloud = Cloud(
                name=f"frame {f.index}", path=f"datasets/rec/{f.entry.cloud}", format="ply",
                points=len(f.cloud()), sha256="0" * 64, size_bytes=1, has_rgb=True,
                has_normals=False, dataset_id=row.id, frame_index=f.index, pose=f.pose.tolist(),
            )  # fmt: skip
            clouds.append(cloud)
        s.add_all(clouds)
        job = Job(kind="run", status=JobStatus.done, result=RESULT.model_dump(mode="json"))
        queued = Job(kind="run", status=JobStatus.running)
        s.add_all([job, queued])
        s.flush()
        s.add_all([
            Run(id=job.id, pipeline="grasp", dataset_id=row.id, cloud_id=clouds[0].id),
            Run(id=queued.id, pipeline="grasp", dataset_id=row.id),
        ])  # fmt: skip
        kept = Label(cloud_id=clouds[1].id, base=[0, 0.3, 1.2], top=[0, -0.4, 1.2], radius_m=0.005,
                     status=LabelStatus.accepted)  # fmt: skip
        dropped = Label(cloud_id=clouds[0].id, base=[0, 0, 1], top=[0, 1, 1], radius_m=0.005,
                        status=LabelStatus.rejected)  # fmt: skip
        s.add_all([kept, dropped])
        s.flush()
        measure = Job(kind="measure", status=JobStatus.done, params={"run_id": job.id})
        s.add(measure)
        s.flush()
        s.add_all([
            Reading(source=ReadingSource.automated, force_n=30.0, label_id=kept.id,
                    force_trace_n=[1.0, 30.0, 5.0], trace_t_s=[0.0, 0.5, 1.0], taken_by="op",
                    taken_at=TAKEN),
            Reading(source=ReadingSource.automated, force_n=20.0, job_id=measure.id,
                    force_trace_n=[2.0, 20.0], trace_t_s=[0.0, 0.25], taken_by="op",
                    taken_at=TAKEN.replace(minute=40)),
            Reading(source=ReadingSource.manual, force_n=99.0, taken_by="op",
                    taken_at=TAKEN),  # of nothing here: not exported
        ])  # fmt: skip
        s.commit()
        ids = {"run": job.id, "queued": queued.id, "kept": kept.id, "created": row.created_at}
    engine.dispose()
    return {"data": data, "dataset": ds, **ids}


def test_a_dataset_with_a_result_json(tmp_path: Path) -> None:
    ds = make_dataset(tmp_path / "ds")
    result = RESULT.write(tmp_path / "result.json")
    out = tmp_path / "ds.mcap"
    proc = run("export", "mcap", ds.root, "--result", result, "--result-frame", 2, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"wrote {out}: ") and "/stalkbot/cloud 3" in proc.stdout
    back = read_back(out)
    assert {t: n for t, (_, _, n) in back.topics().items()} == {
        "/tf": 3, "/stalkbot/cloud": 3, "/stalkbot/detections": 1, "/stalkbot/grasp_points": 1,
        "/stalkbot/joint_states": 6,
    }  # fmt: skip
    ((_, scene),) = back.decoded("/stalkbot/detections")
    assert scene["entities"][0]["frame_id"] == "camera_2"
    _, msg = back.decoded("/stalkbot/cloud")[0]
    points = cloud_points(msg)
    xyz = np.column_stack([points["x"], points["y"], points["z"]])
    np.testing.assert_allclose(xyz, ds.frames[0].cloud().xyz, atol=2e-7)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "ds.mcap", "result.json"]


def test_a_stored_run(store: dict[str, object], tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    proc = run("export", "mcap", "--run", store["run"], "--data", store["data"], "--out", out)
    assert proc.returncode == 0, proc.stderr
    back = read_back(out)
    counts = {t: n for t, (_, _, n) in back.topics().items()}
    assert counts == {
        "/tf": 3, "/stalkbot/cloud": 3, "/stalkbot/detections": 1, "/stalkbot/grasp_points": 1,
        "/stalkbot/labels": 1, "/stalkbot/readings": 2, "/stalkbot/force": 5,
    }  # fmt: skip
    assert back.metadata["stalkbot"]["run_id"] == str(store["run"])
    # frames without stamps: from when the dataset was stored, 0.1 s apart
    start = _ns(store["created"])  # type: ignore[arg-type]
    assert [t for t, _ in back.decoded("/stalkbot/cloud")] == [start + k * 10**8 for k in range(3)]
    ((_, labels),) = back.decoded("/stalkbot/labels")  # the rejected one is not drawn
    assert [(e["id"], e["frame_id"]) for e in labels["entities"]] == [
        (f"label-{store['kept']}", "camera_1")
    ]
    force = back.decoded("/stalkbot/force")
    of_label = [(t, f) for t, f in force if f["label_id"] == store["kept"]]
    assert [t - _ns(TAKEN) for t, _ in of_label] == [0, 500_000_000, 1_000_000_000]
    assert [f["force_n"] for _, f in of_label] == [1.0, 30.0, 5.0]
    assert sorted(f["force_n"] for _, f in force if f["label_id"] is None) == [2.0, 20.0]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        ((), "give a DATASET folder or --run ID"),
        (("{ds}", "--run", "1"), "give a DATASET folder or --run ID"),
        (("{tmp}/nonesuch",), "no such dataset directory"),
        (("{ds}", "--result", "{tmp}/bad.json"), "not valid JSON"),
        (("{ds}", "--result-frame", "7", "--result", "{tmp}/ok.json"), "frame 7 is not one"),
        (("{ds}", "--data", "{tmp}"), "--data goes with --run"),
        (("{ds}", "--compression", "rar"), "--compression"),
        (("--run", "1", "--data", "{tmp}/empty"), "no stalkbot store"),
        (("--run", "999", "--data", "{data}"), "run 999 does not exist"),
        (("--run", "{queued}", "--data", "{data}"), "has no result to export"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    store: dict[str, object], tmp_path: Path, args: tuple[str, ...], needle: str
) -> None:
    ds = make_dataset(tmp_path / "ds", joints=False)
    (tmp_path / "bad.json").write_text("{not json")
    RESULT.write(tmp_path / "ok.json")
    (tmp_path / "empty").mkdir()
    values = {"ds": ds.root, "tmp": tmp_path, "data": store["data"], "queued": store["queued"]}
    out = tmp_path / "out.mcap"
    proc = run("export", "mcap", *(a.format(**values) for a in args), "--out", out)
    assert_error(proc, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "ds", "empty", "ok.json"]


def test_an_output_folder_that_does_not_exist(tmp_path: Path) -> None:
    ds = make_dataset(tmp_path / "ds", joints=False)
    proc = run("export", "mcap", ds.root, "--out", tmp_path / "no" / "x.mcap")
    assert_error(proc, "does not exist")
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


@pytest.mark.slow
def test_bench_mcap_prints_its_figures(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    args = ["bench", "mcap", "--frames", 2, "--scale", 0.1, "--runs", 2, "--data-dir", cache]
    proc = run(*args, "--json", tmp_path / "figures.json")
    assert proc.returncode == 0, proc.stderr
    figures = json.loads((tmp_path / "figures.json").read_text())
    assert json.loads(proc.stdout) == figures
    assert figures["frames"] == 2 and figures["runs"] == 2 and figures["points"] > 1000
    assert 0 < figures["min_s"] <= figures["median_s"] <= figures["max_s"]
    assert figures["messages"]["/stalkbot/cloud"] == 2 and figures["size_mb"] > 0
    assert figures["meets_target"] == (figures["median_s"] < figures["target_s"])
    cached = sorted(p.name for p in cache.iterdir())
    assert cached == ["s7-1000-f2-x0.1", "s7-1000-f2-x0.1-grasp-result.json"]
    again = run(*args)  # the dataset and its result come from the cache
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["grasp_points"] == figures["grasp_points"]
