"""Pipeline A on digital-twin duo3d scenes: the chosen target is a true stalk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.cylinder.detect import detect_cylinders
from pipeline.evaluate import match_stalks, score_grasp_points
from pipeline.results import GraspPoint, Stalk
from pipeline.twin import STALK_BASE, generate_dataset

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seed", [3, 11])
def test_target_is_a_true_stalk(tmp_path: Path, seed: int) -> None:
    ds = generate_dataset(tmp_path / "twin", "duo3d", seed, frames=1, stereo=False)
    frame = ds.frames[0]
    pose = frame.pose
    r, t = pose[:3, :3], pose[:3, 3]
    up_cam = r.T @ np.array([0.0, 0.0, 1.0])  # world up in the camera frame
    cloud = frame.cloud()
    res = detect_cylinders(cloud, up=up_cam, seed=seed).result
    assert res.target is not None, res.reason
    target = res.stalks[res.target]
    world = Stalk(
        base=tuple(r @ np.array(target.base) + t),  # type: ignore[arg-type]
        top=tuple(r @ np.array(target.top) + t),  # type: ignore[arg-type]
        radius=target.radius,
    )
    ev = match_stalks([world], ds.truth)
    assert ev.matches, f"target {world} matches no true stalk"
    truth = {s.id: s for s in ds.truth.stalks}[ev.matches[0].truth_id]
    assert abs(target.radius - truth.radius) < 0.003  # touching tillers inflate it most
    # The point the arm is sent to (the axis at the manipulation plane) lies on that stalk.
    crossing = r @ np.array(target.crossing) + t  # type: ignore[attr-defined]
    grasp = score_grasp_points([GraspPoint(position=tuple(crossing))], ds.truth)  # type: ignore[arg-type]
    assert grasp.per_point_truth_ids == [truth.id]
    # The labels agree: most points on the target's surface (within 5 mm, between base and
    # top) are labelled as that stalk.
    base, top = np.array(target.base), np.array(target.top)
    axis = (top - base) / np.linalg.norm(top - base)
    q = cloud.xyz - base
    along = q @ axis
    dist = np.linalg.norm(q - np.outer(along, axis), axis=1)
    on = (
        (np.abs(dist - target.radius) < 0.005)
        & (along >= 0)
        & (along <= np.linalg.norm(top - base))
    )
    labels = frame.labels()[on]
    assert np.mean(labels == STALK_BASE + truth.id) > 0.5  # leaves touch stalks at nodes
    assert target.score >= 10  # a clear vote among the 30 repeats
