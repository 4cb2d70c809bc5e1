"""Pipeline A on real scans: a laser-scanned tree trunk (TreeQSM reference) and maize stems.

Data: ``../shared/data/tree_archi`` (aRchi Tree_1: TLS cloud + TreeQSM cylinder model) and
``../shared/data/maize_label3dmaize/S2`` (handheld-scanner maize shoots in millimetres, stem =
label 1); see each folder's SOURCE.md.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.cylinder.detect import detect_cylinders
from pipeline.cylinder.params import CylinderParams

pytestmark = pytest.mark.slow


def _axis(stalk: object) -> np.ndarray:
    d = np.subtract(stalk.top, stalk.base)  # type: ignore[attr-defined]
    return d / np.linalg.norm(d)


def test_tree_trunk_radius_at_breast_height(shared_data: Path) -> None:
    folder = shared_data / "tree_archi"
    las = laspy.read(folder / "Tree_1_point_cloud.las")
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    qsm = np.loadtxt(folder / "Tree_1_TreeQSM.txt")
    stem = qsm[qsm[:, 12] == 1]  # branch_ID 1 = the stem
    height = xyz[:, 2].min() + 1.3  # breast height above the lowest point
    start_z = stem[:, 4]
    end_z = start_z + stem[:, 1] * stem[:, 7]  # start + length * axis_z
    model = stem[(start_z <= height) & (end_z >= height)][0]
    model_radius = model[0]

    # A trunk, not a stalk: radius limits widened to its size, 3 cm tolerance for bark and
    # scanner noise, the second point anywhere in a 0.5 m cell, no camera pass-through.
    params = CylinderParams(
        radius_min_m=0.1,
        radius_max_m=0.5,
        inlier_distance_m=0.03,
        pair_cell_m=0.5,
        pass_through_m=None,
        refine_robust_scale_m=0.01,
    )
    trunk = xyz[np.abs(xyz[:, 2] - height) < 0.5]
    res = detect_cylinders(
        PointCloud(trunk), up=(0, 0, 1), plane_height_m=height, params=params, seed=0
    ).result
    assert res.target is not None, res.reason
    fit = res.stalks[res.target]
    # Measured: 0.267 m against the model's 0.247 m (+8 %); the scan's points in this slice
    # lie a median 0.266 m from the model's own axis, so the fit follows the points.
    assert abs(fit.radius - model_radius) / model_radius < 0.10


def test_maize_stem_axes(shared_data: Path) -> None:
    folder = shared_data / "maize_label3dmaize" / "S2" / "3-Fine"
    files = sorted(folder.glob("*.txt"))
    assert len(files) == 12, f"the 12 Label3DMaize S2 shoots are not all in {folder}"
    # Maize stems are thinner than sorghum's (2-14 mm radius) and the scans are sparser than
    # a stereo cloud: radius limits 2-20 mm, 3 mm tolerance; "roughly y-up" with tilts of up to
    # 0.4 rad from y, so the angle limit is 0.4 rad around up = +y.
    params = CylinderParams(
        radius_min_m=0.002,
        radius_max_m=0.02,
        inlier_distance_m=0.003,
        max_axis_angle_rad=0.4,
        pass_through_m=None,
    )
    good = []
    for f in files:
        data = np.loadtxt(f)
        xyz = data[:, :3] / 1000.0  # millimetres -> metres
        stem = xyz[data[:, 3] == 1]
        centred = stem - stem.mean(axis=0)
        principal = np.linalg.eigh(centred.T @ centred)[1][:, -1]
        res = detect_cylinders(PointCloud(xyz), up=(0, 1, 0), params=params, seed=0).result
        if res.target is None:
            continue
        angle = np.arccos(min(1.0, abs(_axis(res.stalks[res.target]) @ principal)))
        if angle <= 0.1:
            good.append(f.name)
    # Measured: 7 of 12 (all three V12, all three V9, one V6). The other five are V3/V6
    # seedlings whose labelled stem is 45-81 mm long, 2-4 mm in radius and lies along z,
    # not y, so up = +y does not hold for them.
    assert len(good) >= 7, good
