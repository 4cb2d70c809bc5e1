"""The batch on the local process pool and on Ray (2 workers of a local Ray, the files shipped
to them) stores the same results; a missing or corrupt dataset fails only its own item; a
Ray address that does not answer is one line within 30 s."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from batch_support import FAST
from sqlmodel import Session, select

from pipeline.errors import StalkbotError
from pipeline.evaluate import match_stalks
from pipeline.registry import PIPELINES
from pipeline.results import DetectionResult
from pipeline.twin.dataset import load_dataset
from server.services.batch.engines import EngineParams, open_engine
from server.services.batch.runner import BatchInput, BatchSpec, run_batch
from server.store.db import make_engine, migrate
from server.store.models import BatchItem, Cloud, Dataset, Detection, Job, Run


def _batch(
    data: Path, folders: list[Path], engine: str, workers: int = 2, pipeline: str = "cylinder"
) -> dict[str, Any]:
    db = make_engine(f"sqlite:///{data / 'stalkbot.db'}")
    migrate(db)
    params = PIPELINES[pipeline].params_with(None, FAST if pipeline == "cylinder" else {})
    spec = BatchSpec(pipeline=pipeline, params=params,
                     engine=EngineParams(engine=engine, workers=workers))  # type: ignore[arg-type]  # fmt: skip
    try:
        return run_batch(db, data, [BatchInput(str(f), folder=f) for f in folders], spec)
    finally:
        db.dispose()


def _stored(data: Path) -> dict[str, list[tuple[Any, ...]]]:
    """Each dataset's (by checksum) stored detections."""
    db = make_engine(f"sqlite:///{data / 'stalkbot.db'}")
    out: dict[str, list[tuple[Any, ...]]] = {}
    with Session(db) as s:
        for run in s.exec(select(Run)).all():
            ds = s.get(Dataset, run.dataset_id)
            assert ds is not None and ds.kind == "folder" and run.run_key
            dets = s.exec(select(Detection).where(Detection.run_id == run.id)
                          .order_by(Detection.k)).all()  # type: ignore[arg-type]  # fmt: skip
            out[ds.manifest_sha256] = [(d.k, d.base, d.top, d.radius_m, d.score) for d in dets]
    db.dispose()
    return out


def _rescored(data: Path, items: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each item's stored run scored again here: its stalks against the twin's own truth,
    placed in the first frame's camera by the dataset's first pose."""
    db = make_engine(f"sqlite:///{data / 'stalkbot.db'}")
    out = []
    with Session(db) as s:
        for item in items:
            job = s.get(Job, item["run_id"])
            assert job is not None and job.result is not None, item
            stalks = DetectionResult.model_validate(job.result).stalks
            ds = load_dataset(item["dataset"])
            truth = ds.truth.transformed(np.linalg.inv(ds.frames[0].pose), "camera0")
            out.append({"source": "truth", **match_stalks(stalks, truth).scores.model_dump()})
    db.dispose()
    return out


@pytest.mark.slow
def test_local_and_ray_engines_store_identical_results(
    twin_folders: list[Path], local_ray: Any, tmp_path: Path
) -> None:
    local = _batch(tmp_path / "local", twin_folders, "local")
    ray = _batch(tmp_path / "ray", twin_folders, "ray")
    for summary in (local, ray):
        assert (summary["done"], summary["skipped"], summary["failed"]) == (6, 0, 0), summary[
            "failures"
        ]
    # the scores are of the stored stalks against each twin's truth (recomputed here), and
    # pipeline A found true stalks: a batch scored against the wrong truth or frame finds none
    scores = [{k: v for k, v in i["score"].items() if k != "grasp_points"} for i in local["items"]]
    assert scores == _rescored(tmp_path / "local", local["items"])
    assert sum(s["tp"] for s in scores) > 0
    assert ray["engine"] == "ray" and local["engine"] == "local"
    stored_local, stored_ray = _stored(tmp_path / "local"), _stored(tmp_path / "ray")
    assert len(stored_local) == 6 and any(stored_local.values())
    assert stored_local == stored_ray
    assert [i["score"] for i in local["items"]] == [i["score"] for i in ray["items"]]


@pytest.mark.slow
def test_a_stitched_cloud_comes_back_from_a_ray_worker(
    local_ray: Any, tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> None:
    from pipeline.twin.generate import generate_dataset
    from server.services.tasks import sha256_file

    folder = tmp_path_factory.mktemp("flash") / "flash"
    generate_dataset(folder, "flash", 3, frames=2, scale=0.2, stereo=False)
    for engine in ("local", "ray"):
        summary = _batch(tmp_path / engine, [folder], engine, 1, "stalks")
        assert summary["done"] == 1, summary["failures"]
        db = make_engine(f"sqlite:///{tmp_path / engine / 'stalkbot.db'}")
        with Session(db) as s:
            run = s.exec(select(Run)).one()
            cloud = s.get(Cloud, run.cloud_id)
            assert cloud is not None and cloud.frame_index is None and cloud.points > 0
            assert sha256_file(tmp_path / engine / cloud.path) == cloud.sha256
        db.dispose()
    assert _stored(tmp_path / "local") == _stored(tmp_path / "ray")


def test_a_missing_or_corrupt_dataset_fails_only_its_own_run(
    twin_folders: list[Path], tmp_path: Path
) -> None:
    corrupt = tmp_path / "corrupt"
    shutil.copytree(twin_folders[0], corrupt)
    manifest = (corrupt / "manifest.json").read_text()
    (corrupt / "manifest.json").write_text(manifest[: len(manifest) // 2])  # cut short
    truncated = tmp_path / "truncated"
    shutil.copytree(twin_folders[1], truncated)
    (truncated / "manifest.json").write_text((truncated / "manifest.json").read_text() + "\n")
    for cloud in truncated.rglob("*.ply"):
        cloud.write_bytes(cloud.read_bytes()[:200])
    (tmp_path / "empty").mkdir()
    folders = [twin_folders[2], tmp_path / "missing", corrupt, truncated, tmp_path / "empty"]
    summary = _batch(tmp_path / "data", folders, "local")
    assert (summary["done"], summary["failed"]) == (1, 4), summary
    reasons = {f["dataset"]: f["error"] for f in summary["failures"]}
    assert "no such folder" in reasons[str(tmp_path / "missing")]
    assert "no manifest.json" in reasons[str(tmp_path / "empty")]
    assert reasons[str(corrupt)] and reasons[str(truncated)]
    assert all("\n" not in r for r in reasons.values())
    db = make_engine(f"sqlite:///{tmp_path / 'data' / 'stalkbot.db'}")
    with Session(db) as s:
        items = s.exec(select(BatchItem).order_by(BatchItem.position)).all()  # type: ignore[arg-type]
        assert [i.status for i in items] == ["done", "failed", "failed", "failed", "failed"]
        assert all(i.error for i in items[1:]) and len(s.exec(select(Run)).all()) == 1
    db.dispose()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_ray_address_that_does_not_answer_is_one_line_within_30_s() -> None:
    t0 = time.monotonic()
    with pytest.raises(StalkbotError, match=r"no Ray cluster answers at 127\.0\.0\.1:") as caught:
        open_engine(EngineParams(engine="ray", address=f"127.0.0.1:{_free_port()}"))
    assert "\n" not in str(caught.value)
    # something listens, but not Ray: it says nothing back
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        held: list[socket.socket] = []
        threading.Thread(target=lambda: held.append(server.accept()[0]), daemon=True).start()
        port = server.getsockname()[1]
        with pytest.raises(StalkbotError, match=rf"127\.0\.0\.1:{port}"):
            open_engine(
                EngineParams(engine="ray", address=f"127.0.0.1:{port}", connect_timeout_s=2)
            )
        for conn in held:
            conn.close()
    assert time.monotonic() - t0 < 30
    with pytest.raises(StalkbotError, match="not host:port"):
        open_engine(EngineParams(engine="ray", address="nowhere"))
