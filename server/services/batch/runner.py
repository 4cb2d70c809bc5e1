"""A batch: one pipeline with one set of parameters over many datasets, every run stored, each
scored where the dataset has truth or accepted labels, resumable.

:func:`run_batch` opens the engine before it writes anything (a Ray that does not answer
stops the batch before it starts; the parameters come validated in the spec). Each dataset is
keyed (:func:`pipeline.batch.run_key`: its manifest's checksum, the pipeline, the parameters);
a dataset whose key already has a finished run in the store is *skipped*, so a batch started
again after an interruption does only what is left. The others run on the engine; as each ends
its run is stored in one transaction (a job row of kind ``run`` like the API's, the run with
its key, its detections, the stitched cloud, the dataset itself when the store did not know
it, and the batch's item), so an interrupted batch loses at most the runs in flight. A dataset
that is missing or corrupt fails only its own item, with the reason.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field, SerializeAsAny
from sqlalchemy import Engine
from sqlmodel import Session, select

from pipeline.batch import Eta, run_key
from pipeline.cloud import atomic_directory, atomic_write
from pipeline.progress import CancelToken, ProgressCallback, report
from pipeline.registry import PIPELINES
from pipeline.results import PipelineName
from server.services.batch.engines import BatchEngine, EngineParams, error_text, open_engine
from server.services.batch.task import pack_dataset, run_dataset
from server.services.tasks import sha256_file
from server.store.datasets import record_dataset
from server.store.models import (
    Batch,
    BatchItem,
    Cloud,
    Dataset,
    Job,
    JobStatus,
    Label,
    LabelStatus,
    Run,
    utcnow,
)
from server.store.runs import store_run_output


class BatchSpec(BaseModel):
    """What a batch runs: the pipeline, the name of the parameter set its ``params`` (the
    pipeline's parameter model, validated once by whoever made the spec) started from, and
    the engine."""

    pipeline: PipelineName
    preset: str | None = None
    params: SerializeAsAny[BaseModel]
    engine: EngineParams = Field(default_factory=EngineParams)


@dataclass
class BatchInput:
    """A dataset of a batch: a folder (registered into the store when it is new), or a stored
    dataset's id; ``name`` is how the summary names it."""

    name: str
    folder: Path | None = None
    dataset_id: int | None = None


@dataclass
class _Item:
    position: int
    name: str
    folder: Path | None = None
    dataset_id: int | None = None
    key: str | None = None
    status: str = "pending"
    error: str | None = None
    run_id: int | None = None
    seconds: float | None = None
    score: dict[str, Any] | None = None
    same_as: int | None = None
    worker: str | None = None
    ended_s: float | None = None

    def public(self) -> dict[str, Any]:
        return {
            "position": self.position,
            "dataset": self.name,
            "dataset_id": self.dataset_id,
            "status": self.status,
            "run_id": self.run_id,
            "seconds": self.seconds,
            "score": self.score,
            "error": self.error,
            "worker": self.worker,
            "ended_s": self.ended_s,
        }


def _finished_run(session: Session, key: str) -> Run | None:
    query = (
        select(Run)
        .join(Job, Job.id == Run.id)  # type: ignore[arg-type]
        .where(Run.run_key == key, Job.status == JobStatus.done)
        .order_by(Run.id)  # type: ignore[arg-type]
    )
    return session.exec(query).first()


def _resolve(session: Session, data: Path, item: _Item, pipeline: str, params: Any) -> None:
    """The item's folder, checksum and key; skipped if its run is in the store already,
    failed if it is not a dataset."""
    if item.dataset_id is not None:
        ds = session.get(Dataset, item.dataset_id)
        if ds is None:
            item.status, item.error = "failed", f"no dataset {item.dataset_id}"
            return
        item.folder, sha = data / ds.path, ds.manifest_sha256
    else:
        assert item.folder is not None
        manifest = item.folder / "manifest.json"
        if not item.folder.is_dir():
            item.status, item.error = "failed", f"{item.folder}: no such folder"
            return
        if not manifest.is_file():
            item.status, item.error = "failed", f"{item.folder}: not a dataset (no manifest.json)"
            return
        sha = sha256_file(manifest)
        known = session.exec(select(Dataset).where(Dataset.manifest_sha256 == sha)).first()
        item.dataset_id = None if known is None else known.id
    item.key = run_key(sha, pipeline, params)
    done = _finished_run(session, item.key)
    if done is not None:
        item.status, item.run_id = "skipped", done.id
        item.dataset_id = item.dataset_id or done.dataset_id
        item.score = _score(session, item, done)


def _truth(session: Session, item: _Item, pipeline: str, pose: Any) -> Any:
    """What the run on ``item`` is scored against, in its result's frame (the first frame's
    camera): the dataset's truth, else the accepted labels on its clouds in that frame."""
    from pipeline.evaluate import Truth, TruthStalk

    path = None if item.folder is None else item.folder / "truth.json"
    if path is not None and path.is_file() and pose is not None:
        truth = PIPELINES[pipeline].scored_truth(Truth.read(path))
        return "truth", truth.transformed(np.linalg.inv(np.asarray(pose)), "camera0")
    if item.dataset_id is None:
        return None, None
    query = (
        select(Label)
        .join(Cloud, Cloud.id == Label.cloud_id)  # type: ignore[arg-type]
        .where(Cloud.dataset_id == item.dataset_id, Label.status == LabelStatus.accepted)
        .where((Cloud.frame_index == 0) | (Cloud.frame_index.is_(None)))  # type: ignore[union-attr]
    )
    labels = session.exec(query).all()
    if not labels:
        return None, None
    up = (0.0, 0.0, 1.0)
    if pose is not None:
        u = np.asarray(pose)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        up = (float(u[0]), float(u[1]), float(u[2]))
    stalks = [
        TruthStalk(id=int(lb.id or 0), base=tuple(lb.base), top=tuple(lb.top), radius=lb.radius_m)  # type: ignore[arg-type]
        for lb in labels
    ]
    return "labels", Truth(frame="camera0", up=up, min_visible_points=0, stalks=stalks)


def _score(session: Session, item: _Item, run: Run) -> dict[str, Any] | None:
    """Precision, recall, F1 (and grasp points') of a stored run, or None without truth."""
    from pipeline.evaluate import evaluate_result
    from pipeline.results import DetectionResult

    job = session.get(Job, run.id)
    cloud = None if run.cloud_id is None else session.get(Cloud, run.cloud_id)
    if job is None or job.result is None:
        return None
    source, truth = _truth(session, item, run.pipeline, None if cloud is None else cloud.pose)
    if truth is None:
        return None
    result = DetectionResult.model_validate(job.result)
    scored = evaluate_result(result.stalks, result.grasp_points, truth)
    out: dict[str, Any] = {"source": source, **scored["stalks"]["scores"]}
    if "grasp_points" in scored:
        g = scored["grasp_points"]
        out["grasp_points"] = {k: g[k] for k in ("correct", "wrong", "precision", "coverage")}
    return out


def _copy_dataset(folder: Path, data: Path) -> str:
    """``folder`` copied into the data directory (hard links where the disk allows: the files
    are not rewritten in place); its path relative to it."""
    rel = f"datasets/{uuid.uuid4().hex}"

    def link(src: str, dst: str) -> None:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)

    (data / "datasets").mkdir(parents=True, exist_ok=True)
    with atomic_directory(data / rel, "dataset") as staged:
        shutil.copytree(folder, staged, copy_function=link, dirs_exist_ok=True)
    return rel


def _store(
    session: Session, data: Path, item: _Item, value: dict[str, Any], ctx: dict[str, Any]
) -> None:
    """An ended run, in the caller's transaction (see the module docstring)."""
    result = value["result"]
    now = utcnow()
    job = Job(
        kind="run",
        status=JobStatus.done,
        progress=1.0,
        message="done",
        params={"pipeline": ctx["pipeline"], **ctx["record"], "batch_id": ctx["batch_id"]},
        result=result,
        user_id=ctx["user_id"],
        started_at=now - timedelta(seconds=float(value["seconds"])),
        finished_at=now,
    )
    session.add(job)
    session.flush()
    if item.dataset_id is None:
        assert item.folder is not None and value["facts"] is not None
        rel = _copy_dataset(item.folder, data)
        ds = record_dataset(session, job, value["facts"], rel, item.folder.name[:200], "folder")
        item.dataset_id = ds.id
    run = Run(
        id=int(job.id or 0),
        pipeline=ctx["pipeline"],
        params=ctx["record"],
        dataset_id=item.dataset_id,
        run_key=item.key,
    )
    rel = None
    if value.get("stitched_path"):  # written in place by a worker on this disk
        rel = Path(value["stitched_path"]).relative_to(data).as_posix()
    elif value.get("stitched_bytes") is not None:  # shipped back from a worker elsewhere
        rel = f"clouds/{uuid.uuid4().hex}.ply"
        with atomic_write(data / rel) as f:
            f.write(np.asarray(value["stitched_bytes"], dtype=np.uint8).tobytes())
    store_run_output(session, run, value, stitched_path=rel, user_id=ctx["user_id"])
    item.status, item.run_id, item.seconds = "done", run.id, float(value["seconds"])
    item.score = _score(session, item, run)


def _new_cloud_path(data: Path) -> str:
    return str(data / "clouds" / f"{uuid.uuid4().hex}.ply")


def _item_row(batch_id: int, item: _Item) -> BatchItem:
    return BatchItem(
        batch_id=batch_id,
        position=item.position,
        name=item.name[:500],
        dataset_id=item.dataset_id,
        run_id=item.run_id,
        status=item.status,
        error=item.error,
        seconds=item.seconds,
        score=item.score,
    )


def run_batch(
    db: Engine,
    data: Path,
    inputs: list[BatchInput],
    spec: BatchSpec,
    *,
    user_id: int | None = None,
    job_id: int | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    engine: BatchEngine | None = None,
    batch_id: int | None = None,
) -> dict[str, Any]:
    """Run the batch (module docstring) and return its summary; ``engine`` (default: the one
    ``spec`` names, opened and closed here) may be a caller's, kept open across batches;
    ``batch_id`` is a batch row made beforehand (the API's), else one is made here."""
    params = spec.params
    record = {"preset": spec.preset, **params.model_dump(mode="json")}
    own_engine = engine is None
    engine = engine if engine is not None else open_engine(spec.engine)
    t0 = time.perf_counter()
    made: int | None = None
    try:
        with Session(db) as session:
            batch = (
                Batch(pipeline=spec.pipeline, engine=engine.name, workers=engine.workers)
                if batch_id is None
                else session.get(Batch, batch_id)
            )
            assert batch is not None
            batch.job_id, batch.params, batch.user_id = job_id, record, user_id
            batch.engine, batch.workers = engine.name, engine.workers
            session.add(batch)
            session.commit()
            batch_id = made = int(batch.id or 0)
            items = [_Item(i, x.name, x.folder, x.dataset_id) for i, x in enumerate(inputs)]
            first_of: dict[str, int] = {}
            for item in items:
                _resolve(session, data, item, spec.pipeline, params)
                if item.status == "pending" and item.key is not None:
                    if item.key in first_of:  # the same dataset twice: run it once
                        item.status, item.same_as = "skipped", first_of[item.key]
                    first_of.setdefault(item.key, item.position)
            for item in items:
                if item.status != "pending" and item.same_as is None:
                    session.add(_item_row(batch_id, item))
            session.commit()
        eta = Eta(len(items))
        for item in items:
            if item.status != "pending":
                eta.end(timed=False)
        report(progress, eta.fraction, eta.text())
        todo = [it for it in items if it.status == "pending"]
        ctx = {"pipeline": spec.pipeline, "record": record, "batch_id": batch_id,
               "user_id": user_id}  # fmt: skip
        (data / "clouds").mkdir(parents=True, exist_ok=True)
        head = (spec.pipeline, params)
        calls = [
            (*head, str(it.folder), None, it.dataset_id is None, _new_cloud_path(data))
            for it in todo
        ]

        def ship(i: int, args: tuple[Any, ...]) -> tuple[Any, ...]:
            # No shared disk: the dataset's files travel with the call, the stitched cloud
            # comes back with its result.
            folder = todo[i].folder
            assert folder is not None
            return (*args[:2], None, pack_dataset(folder), args[4], None)

        prepare = ship if engine.ships_files else None
        for out in engine.map_unordered(run_dataset, calls, cancel, prepare):
            item = todo[out.index]
            item.ended_s = time.perf_counter() - t0  # when its worker was free again
            item.worker = out.value.get("worker") if out.ok else None
            with Session(db) as session:
                if out.ok:
                    known = item.dataset_id
                    try:
                        _store(session, data, item, out.value, ctx)
                    except Exception as exc:  # e.g. a file the store could not write
                        session.rollback()  # none of the run's rows, nor a new dataset's
                        item.dataset_id, item.run_id, item.score = known, None, None
                        item.status = "failed"
                        item.error = f"storing the run failed: {error_text(exc)}"
                else:
                    item.status, item.error = "failed", out.error
                session.add(_item_row(batch_id, item))
                session.commit()
            eta.end(timed=True)
            report(progress, eta.fraction, eta.text())
        return _finish(db, batch_id, items, engine, time.perf_counter() - t0, cancel)
    except BaseException as exc:  # Ctrl-C, a kill's SIGTERM, a bug: say so on the batch
        if made is not None:
            mark_ended(db, made, "interrupted", error_text(exc) or type(exc).__name__)
        raise
    finally:
        if own_engine:
            engine.close()


def mark_ended(db: Engine, batch_id: int, state: str, error: str) -> None:
    """A batch that stopped before its summary: its state and why (what it stored stays)."""
    with Session(db) as session:
        batch = session.get(Batch, batch_id)
        if batch is not None and batch.status == "running":
            batch.status, batch.finished_at = state, utcnow()
            batch.summary = {"status": state, "error": error}
            session.add(batch)
            session.commit()


def _finish(
    db: Engine,
    batch_id: int,
    items: list[_Item],
    engine: BatchEngine,
    seconds: float,
    cancel: CancelToken | None,
) -> dict[str, Any]:
    """The summary: stored on the batch, and returned."""
    for item in items:
        if item.same_as is not None:
            first = items[item.same_as]
            item.run_id, item.dataset_id, item.score = first.run_id, first.dataset_id, first.score
            item.error = f"the same dataset as {first.name}"
            if first.status in ("failed", "pending"):
                item.status = first.status
        if item.status == "pending":
            item.status, item.error = "cancelled", "the batch was cancelled first"
    count = {s: sum(it.status == s for it in items) for s in ("done", "skipped", "failed")}
    ran = [it.seconds for it in items if it.status == "done" and it.seconds is not None]
    cancelled = cancel is not None and cancel.cancelled
    summary = {
        "batch_id": batch_id,
        "status": "cancelled" if cancelled else "done",
        "engine": engine.name,
        "workers": engine.workers,
        "datasets": len(items),
        **count,
        "failures": [
            {"dataset": it.name, "error": it.error} for it in items if it.status == "failed"
        ],
        "items": [it.public() for it in items],
        "seconds": seconds,
        "pipeline_seconds": sum(ran),
        "throughput_per_s": len(ran) / seconds if seconds > 0 else 0.0,
    }
    with Session(db) as session:
        for item in items:
            if item.same_as is not None or item.status == "cancelled":
                session.add(_item_row(batch_id, item))
        batch = session.get(Batch, batch_id)
        assert batch is not None
        batch.status, batch.summary, batch.finished_at = summary["status"], summary, utcnow()
        session.add(batch)
        session.commit()
    return summary
