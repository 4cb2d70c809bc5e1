"""The data a study tunes on: the store's clouds whose labels are accepted, and (for the tests
and the benchmark) twin clouds put in a store with labels from their truth; and a study run as
a tune job of the store from the command line.

A labelled cloud's truth is its accepted labels, as the review scores a run against them
(``server/api/review.py``): in the cloud's frame, the vertical from its pose (a dataset's
stitched or frame cloud: world +z seen from it), else +z; every label required.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel
from sqlalchemy import Engine
from sqlmodel import Session, select

from pipeline.evaluate import Truth, TruthStalk
from server.services.tuning.space import TuneParams
from server.services.tuning.study import TuneCloud, run_study, study_storage
from server.store.models import Cloud, Job, JobStatus, Label, LabelStatus, utcnow


def cloud_up(pose: list[list[float]] | None) -> tuple[float, float, float]:
    """The vertical in a cloud's frame, as the review takes it: world +z seen from its pose."""
    if pose is None:
        return (0.0, 0.0, 1.0)
    up = np.asarray(pose)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return (float(up[0]), float(up[1]), float(up[2]))


def labelled_clouds(
    session: Session, data: Path, cloud_ids: list[int] | None = None
) -> list[TuneCloud]:
    """The store's clouds with at least one accepted label (of ``cloud_ids`` if given), each
    with its accepted labels as truth."""
    query = (
        select(Label, Cloud)
        .join(Cloud, Cloud.id == Label.cloud_id)  # type: ignore[arg-type]
        .where(Label.status == LabelStatus.accepted, Cloud.deleted_at.is_(None))  # type: ignore[union-attr]
        .order_by(Label.id)  # type: ignore[arg-type]
    )
    if cloud_ids is not None:
        query = query.where(Cloud.id.in_(cloud_ids))  # type: ignore[union-attr]
    by_cloud: dict[int, tuple[Cloud, list[Label]]] = {}
    for label, cloud in session.exec(query).all():
        by_cloud.setdefault(int(cloud.id or 0), (cloud, []))[1].append(label)
    out = []
    for cid, (cloud, labels) in sorted(by_cloud.items()):
        up = cloud_up(cloud.pose)
        stalks = [TruthStalk(id=int(lb.id or 0), base=tuple(lb.base), top=tuple(lb.top),  # type: ignore[arg-type]
                             radius=lb.radius_m) for lb in labels]  # fmt: skip
        truth = Truth(frame=f"cloud {cid}", up=up, min_visible_points=0, stalks=stalks)
        out.append(TuneCloud(id=cid, path=str(data / cloud.path), up=up, truth=truth))
    return out


def new_study_name() -> str:
    return f"tune-{uuid.uuid4().hex[:12]}"


def tune_in_store(
    engine: Engine,
    settings: Any,
    tune: TuneParams,
    start: BaseModel,
    start_name: str,
    *,
    cloud_ids: list[int] | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[int, dict[str, Any]]:
    """A study on the store's labelled clouds, recorded as a tune job (running, then done with
    the summary as its result, or failed with the reason): (job id, summary)."""
    with Session(engine) as session:
        clouds = labelled_clouds(session, settings.data, cloud_ids)
    name = new_study_name()
    params = {**tune.model_dump(mode="json"), "start": start_name, "study_name": name,
              "start_params": start.model_dump(mode="json")}  # fmt: skip
    with Session(engine) as session:
        job = Job(kind="tune", status=JobStatus.running, params=params, started_at=utcnow(),
                  message="tuning")  # fmt: skip
        session.add(job)
        session.commit()
        job_id = int(job.id or 0)
    try:
        summary = run_study(tune, start, clouds, study_storage(settings.database()), name,
                            start_name=start_name, log=log)  # fmt: skip
    except BaseException as exc:
        with Session(engine) as session:
            failed = session.get(Job, job_id)
            assert failed is not None
            failed.status = JobStatus.failed
            failed.error = str(exc) or type(exc).__name__
            failed.finished_at = utcnow()
            session.add(failed)
            session.commit()
        raise
    with Session(engine) as session:
        done = session.get(Job, job_id)
        assert done is not None
        done.status, done.progress, done.message = JobStatus.done, 1.0, "done"
        done.result, done.finished_at = summary, utcnow()
        session.add(done)
        session.commit()
    return job_id, summary


def imaged_row_labels(truth: Truth) -> list[TruthStalk]:
    """The truth stalks a labeller marks in a twin cloud: those of the imaged row (row 0, the
    row the robot works; the twin's row 1 is background, as ``bench stalks`` counts it) seen
    with at least the truth's ``min_visible_points``; each marked over the part the camera
    sees, the scene window (``window_m`` along ``up``), as a labeller marks the visible axis,
    not the stalk's top 2 m up (the review matches at 25 % and 75 % of the labels' span)."""
    up = np.asarray(truth.up, dtype=np.float64)
    up /= np.linalg.norm(up)
    out = []
    for s in truth.stalks:
        if getattr(s, "row", 0) != 0 or s.visible_points < truth.min_visible_points:
            continue
        b, t = np.asarray(s.base), np.asarray(s.top)
        if truth.window_m is not None and abs(float((t - b) @ up)) > 1e-9:
            hb, ht = float(b @ up), float(t @ up)
            lo, hi = max(truth.window_m[0], min(hb, ht)), min(truth.window_m[1], max(hb, ht))
            if hi <= lo:
                continue
            b, t = (b + (h - hb) / (ht - hb) * (t - b) for h in (lo, hi))
        out.append(s.model_copy(update={"base": tuple(map(float, b)),
                                        "top": tuple(map(float, t))}))  # fmt: skip
    return out


def add_twin_clouds(
    engine: Engine, data: Path, cache: Path, seeds: list[int], *, frames: int, scale: float,
    progress: Callable[[str], None] | None = None,
) -> list[int]:  # fmt: skip
    """Twin flash scenes (``frames`` frames at image ``scale``, generated into ``cache`` once)
    stitched by ICP from their odometry, stored as clouds of the store in ``data`` (posed in
    the first frame, as a run on a dataset stores its stitched cloud) with accepted labels
    from their truth (:func:`imaged_row_labels`, mapped into the cloud's frame); the clouds'
    ids."""
    from pipeline.cloud import write_cloud
    from pipeline.stalks.bench import scene_dataset, stitched_cloud
    from server.services.tasks import cloud_facts

    (data / "clouds").mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    ids = []
    for seed in seeds:
        if progress is not None:
            progress(f"twin flash seed {seed}")
        ds = scene_dataset(cache, seed, frames=frames, scale=scale)
        cloud, pose, _ = stitched_cloud(ds.frames, "icp")
        rel = f"clouds/tune-twin-flash-{seed}-{uuid.uuid4().hex[:6]}.ply"
        path = write_cloud(cloud, data / rel)
        labels = Truth(stalks=imaged_row_labels(ds.truth))  # in the world, then the cloud's frame
        truth = labels.transformed(np.linalg.inv(pose), "cloud")
        facts = cloud_facts(path)
        with Session(engine) as session:
            row = Cloud(name=f"twin flash seed {seed}", path=rel, pose=pose.tolist(), **facts)
            session.add(row)
            session.flush()
            for s in truth.stalks:
                session.add(Label(cloud_id=int(row.id or 0), base=list(s.base), top=list(s.top),
                                  radius_m=s.radius, status=LabelStatus.accepted))  # fmt: skip
            session.commit()
            ids.append(int(row.id or 0))
    return ids


def tune_job(
    tune: TuneParams, start: BaseModel, start_name: str, clouds: list[TuneCloud],
    database_url: str, study_name: str, *, progress: Callable[[float, str], None], cancel: Any,
) -> dict[str, Any]:  # fmt: skip
    """A tune job of the server (in a worker process): the study on the labelled clouds the
    request picked, from the validated starting parameters, kept beside the server's store;
    its summary."""
    return run_study(
        tune,
        start,
        clouds,
        study_storage(database_url),
        study_name,
        start_name=start_name,
        progress=progress,
        cancel=cancel,
    )
