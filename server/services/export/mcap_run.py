"""A stored run as an MCAP file for Foxglove: its input, result, labels and readings gathered
from the store, then written by :func:`pipeline.recorded.mcap_export.write_mcap`.

What a run brings:

- the frames: a run on a dataset exports the dataset's frames (its result is in the first
  frame's camera frame, :func:`server.services.tasks.detect_on_dataset`); a run on one cloud exports
  that cloud as the only frame, placed by the cloud's pose (the world's origin if it has none);
- its result JSON (the job's), drawn in that frame;
- the labels (not the rejected ones) of the run's cloud, in the result's frame, and, for a
  dataset, of its frames' clouds, each in its frame;
- the readings of those labels, and those the robot took of the run's grasp points, with their
  force traces, at the times they were taken.

Frames without stamps (the twin, a capture) are placed from when the dataset (or the cloud) was
stored, so a session reads in order: the capture, then the readings taken on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlmodel import Session, col, select

from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken, ProgressCallback
from pipeline.recorded.mcap_export import McapSummary, write_mcap
from pipeline.recorded.mcap_inputs import CloudFrame, ForceTrace, LabelMark
from pipeline.recorded.params import McapParams
from pipeline.results import DetectionResult
from server.store.models import Cloud, Dataset, Job, JobStatus, Label, LabelStatus, Reading, Run

if TYPE_CHECKING:  # the dataset module loads OpenCV: imported when a run is exported
    from pipeline.twin.dataset import JointStates


def _ns(t: datetime | None) -> int | None:
    return None if t is None else round(t.timestamp() * 1e9)


def _vec(v: Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def run_result(session: Session, run_id: int) -> tuple[Run, DetectionResult]:
    """The run and its result; a :class:`StalkbotError` if it does not exist or has none."""
    run = session.get(Run, run_id)
    if run is None:
        raise StalkbotError(f"run {run_id} does not exist")
    job = session.get(Job, run.id)
    if job is None or job.status != JobStatus.done or not job.result:
        state = "gone" if job is None else job.status
        raise StalkbotError(f"run {run_id} has no result to export (its job is {state})")
    return run, DetectionResult.model_validate(job.result)


def _labels(session: Session, clouds: dict[int, int | None]) -> tuple[list[LabelMark], set[int]]:
    """The labels of ``clouds`` (cloud id -> dataset frame index, None: the result's frame)
    that are not rejected, and the ids of all their labels (for the readings)."""
    if not clouds:
        return [], set()
    rows = session.exec(
        select(Label).where(col(Label.cloud_id).in_(list(clouds))).order_by(col(Label.id))
    ).all()
    marks = [
        LabelMark(
            _vec(lb.base), _vec(lb.top), float(lb.radius_m), lb.id, str(lb.status),
            clouds[lb.cloud_id],
        )
        for lb in rows
        if lb.status != LabelStatus.rejected
    ]  # fmt: skip
    return marks, {int(lb.id) for lb in rows if lb.id is not None}


def _routine_joints(job: Job | None) -> JointStates | None:
    """The arm's joint states during a measure job's routine (kept in its result), if any."""
    from hardware.penetrometer import JOINT_NAMES
    from pipeline.twin.dataset import JointStates

    result = (job.result or {}) if job is not None else {}
    t_s, q = result.get("joint_t_s") or [], result.get("joint_q") or []
    q_arr = np.asarray(q, dtype=np.float64)
    if not t_s or q_arr.shape != (len(t_s), len(JOINT_NAMES)):
        return None
    nan = np.full_like(q_arr, np.nan)
    stamps = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    return JointStates(stamps, JOINT_NAMES, q_arr, nan, nan.copy())


def _readings(session: Session, run_id: int, label_ids: set[int]) -> list[ForceTrace]:
    """Readings of the labels, and the robot's readings of the run's grasp points (with the
    arm's joint states during them)."""
    found: dict[int, tuple[Reading, Job | None]] = {}
    with_job = select(Reading, Job).join(Job, col(Reading.job_id) == col(Job.id), isouter=True)
    queries = [
        with_job.where(Job.kind == "measure", col(Job.params)["run_id"].as_integer() == run_id)
    ]
    if label_ids:
        queries.append(with_job.where(col(Reading.label_id).in_(sorted(label_ids))))
    for query in queries:
        found |= {int(r.id or 0): (r, job) for r, job in session.exec(query).all()}
    traces = []
    for r, job in sorted(found.values(), key=lambda rj: (rj[0].taken_at, rj[0].id or 0)):
        force, t_s = r.force_trace_n or [], r.trace_t_s or []
        if len(force) != len(t_s):  # a trace without its times cannot be placed in time
            force, t_s = [], []
        traces.append(
            ForceTrace(
                r.id, force, t_s, _ns(r.taken_at), r.label_id, r.force_n, r.diameter_m, r.outcome,
                _routine_joints(job if job is not None and job.kind == "measure" else None),
            )
        )  # fmt: skip
    return traces


def export_run_mcap(
    session: Session,
    data: Path,
    run_id: int,
    out: Path,
    *,
    params: McapParams | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> McapSummary:
    """Write run ``run_id`` of the store (files under ``data``) to the MCAP file ``out``; a
    :class:`StalkbotError` if the run does not exist, has no result or its files are gone."""
    from pipeline.cloud import read_cloud
    from pipeline.twin.dataset import load_dataset

    run, result = run_result(session, run_id)
    clouds: dict[int, int | None] = {}
    source: Any
    start: datetime | None
    if run.dataset_id is not None:
        ds_row = session.get(Dataset, run.dataset_id)
        if ds_row is None:
            raise StalkbotError(f"run {run_id}: its dataset {run.dataset_id} is gone")
        source = load_dataset(data / ds_row.path)
        start = ds_row.created_at
        frame_clouds = session.exec(
            select(Cloud).where(Cloud.dataset_id == ds_row.id, col(Cloud.frame_index).is_not(None))
        ).all()
        clouds |= {int(c.id or 0): c.frame_index for c in frame_clouds}
        if run.cloud_id is not None and run.cloud_id not in clouds:
            clouds[run.cloud_id] = None  # the stitched cloud: in the result's frame
    else:
        cloud = session.get(Cloud, run.cloud_id) if run.cloud_id is not None else None
        if cloud is None:
            raise StalkbotError(f"run {run_id}: its cloud {run.cloud_id} is gone")
        path = data / cloud.path
        if not path.is_file():
            raise StalkbotError(f"run {run_id}: the file of cloud {cloud.id} is missing")
        pose = np.eye(4) if cloud.pose is None else np.asarray(cloud.pose, dtype=np.float64)
        source = [CloudFrame(lambda: read_cloud(path), pose, None, 0)]
        start = cloud.created_at
        clouds[int(cloud.id or 0)] = None
    labels, label_ids = _labels(session, clouds)
    traces = _readings(session, int(run.id), label_ids)
    return write_mcap(
        out,
        source,
        result,
        labels=labels,
        traces=traces,
        start_ns=_ns(start) or 0,
        metadata={"run_id": str(run.id), "dataset_id": str(run.dataset_id)},
        params=params,
        progress=progress,
        cancel=cancel,
    )
