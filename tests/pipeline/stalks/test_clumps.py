"""Clumps and short stretches in pipeline B (pipeline.stalks.clumps, the short-stalk check)."""

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.evaluate import Truth, TruthStalk, match_stalks
from pipeline.stalks.clumps import split_point_regions
from pipeline.stalks.detect import detect_stalks
from pipeline.stalks.params import CircleSplitParams, StalkParams
from pipeline.stalks.slices import slice_histograms

R = 0.012


def front_arc(cx, cy, rng, n=400, r=R, z=(0.0, 0.9), half_angle=1.2):
    """Points and outward normals of the camera-facing (-y) arc of a vertical stalk."""
    t = -0.5 * np.pi + rng.uniform(-half_angle, half_angle, n)
    radial = np.column_stack([np.cos(t), np.sin(t), np.zeros(n)])
    xyz = np.column_stack([cx + r * radial[:, 0], cy + r * radial[:, 1], rng.uniform(*z, n)])
    xyz[:, :2] += rng.normal(0.0, 0.0007, (n, 2))
    nrm = radial + rng.normal(0.0, 0.08, (n, 3))
    return xyz, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def split(parts):
    xyz = np.concatenate([p[0] for p in parts])
    nrm = np.concatenate([p[1] for p in parts])
    lab = np.ones(len(xyz), dtype=np.int32)
    w = 1.0 - np.abs(nrm[:, 2])
    cent = (w[:, None] * xyz[:, :2]).sum(axis=0, keepdims=True) / w.sum()
    return split_point_regions(xyz[:, :2], nrm, w, lab, cent, CircleSplitParams())


def test_two_touching_circles_split_into_two_centroids_at_their_arcs() -> None:
    rng = np.random.default_rng(0)
    gap = 0.002  # surfaces 2 mm apart: one histogram region
    a = front_arc(0.0, 0.0, rng)
    b = front_arc(2 * R + gap, 0.0, rng)
    res = split([a, b])
    assert res.n_split == 1
    assert len(res.centroids_xy) == 2
    expected = np.array([a[0][:, :2].mean(axis=0), b[0][:, :2].mean(axis=0)])
    got = res.centroids_xy[np.argsort(res.centroids_xy[:, 0])]
    assert np.abs(got - expected).max() < 0.004
    # Each circle's points went (nearly all) to its own part.
    labels_a = res.point_region[: len(a[0])]
    assert (labels_a == np.bincount(labels_a).argmax()).mean() > 0.95


def test_three_stalk_clump_splits_in_three() -> None:
    rng = np.random.default_rng(1)
    parts = [front_arc(x, y, rng) for x, y in ((0.0, 0.0), (0.027, 0.004), (0.055, -0.002))]
    assert len(split(parts).centroids_xy) == 3


def test_a_single_stalk_region_is_not_split() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        for r in (0.009, 0.012, 0.017):  # radii either side of the vote radius
            res = split([front_arc(0.0, 0.0, rng, r=r, half_angle=1.4)])
            assert res.n_split == 0
            assert len(res.centroids_xy) == 1


def test_a_flat_leaf_beside_a_stalk_is_not_split_off_as_a_stalk() -> None:
    """A vertical leaf's normals are parallel: its votes smear along it, no second mode
    strong and tight enough... or if it splits, the part is the leaf's, not the stalk's."""
    rng = np.random.default_rng(2)
    stalk = front_arc(0.0, 0.0, rng)
    n = 300
    leaf = np.column_stack([rng.uniform(0.015, 0.06, n), np.full(n, -0.004), np.zeros(n)])
    leaf[:, 1] += rng.normal(0, 0.0005, n)
    leaf_n = np.tile([0.0, -1.0, 0.0], (n, 1))
    res = split([stalk, (leaf, leaf_n)])
    # The stalk's own points keep one part, centred on its arc.
    lab = res.point_region[: len(stalk[0])]
    main = np.bincount(lab).argmax()
    assert (lab == main).mean() > 0.9
    c = res.centroids_xy[main - 1]
    assert np.linalg.norm(c - stalk[0][:, :2].mean(axis=0)) < 0.006


def _cloud(parts, rng, ground=True):
    xyz = [p[0] for p in parts]
    nrm = [p[1] for p in parts]
    if ground:
        g = np.column_stack(
            [rng.uniform(-0.3, 0.5, 60000), rng.uniform(-0.3, 0.3, 60000), np.zeros(60000)]
        )
        g[:, 2] += rng.normal(0, 0.002, len(g))
        xyz.append(g)
        nrm.append(np.tile([0.0, 0.0, 1.0], (len(g), 1)))
    return PointCloud(np.concatenate(xyz), normals=np.concatenate(nrm))


def test_slices_of_two_touching_stalks_get_two_centroids_with_the_split() -> None:
    rng = np.random.default_rng(3)
    parts = [front_arc(0.0, 0.0, rng, n=12000), front_arc(2 * R + 0.003, 0.0, rng, n=12000)]
    cloud = _cloud(parts, rng, ground=False)
    sp = StalkParams.improved().slices
    with_split = slice_histograms(cloud, sp)
    without = slice_histograms(cloud, sp.model_copy(update={"circle_split": None}))
    assert all(s.n_regions == 1 for s in without)
    assert all(s.n_regions == 2 for s in with_split)
    for s in with_split:
        xs = np.sort(s.centroids[:, 0])
        assert abs(xs[0]) < 0.005 and abs(xs[1] - (2 * R + 0.003)) < 0.005


def _truth(x, y, z=(0.0, 0.9)):
    stalk = TruthStalk(id=0, base=(x, y, z[0]), top=(x, y, z[1]), radius=R, visible_points=1000)
    return Truth(window_m=(0.05, 0.85), stalks=[stalk])


def test_a_stalk_seen_over_20_cm_is_kept_by_a_strong_cylinder_check() -> None:
    rng = np.random.default_rng(4)
    stalk = front_arc(0.1, 0.0, rng, n=5000, z=(0.45, 0.65), half_angle=1.3)
    cloud = _cloud([stalk], rng)
    res = detect_stalks(cloud, StalkParams.improved(), levelled=True)
    assert match_stalks(res.stalks, _truth(0.1, 0.0)).scores.tp == 1
    # Without the short-stalk rule its 3-4 centroids make no stalk.
    off = StalkParams.improved().model_copy(update={"short_min_inliers": 0})
    assert detect_stalks(cloud, off, levelled=True).stalks == []


def test_a_short_near_vertical_flat_leaf_strip_is_rejected() -> None:
    rng = np.random.default_rng(5)
    n = 5000
    z = rng.uniform(0.45, 0.65, n)
    x = rng.uniform(0.08, 0.12, n) + 0.05 * (z - 0.45)  # a little off vertical
    leaf = np.column_stack([x, rng.normal(0, 0.0005, n), z])
    nrm = np.tile([0.0, -1.0, 0.0], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    cloud = _cloud([(leaf, nrm / np.linalg.norm(nrm, axis=1, keepdims=True))], rng)
    assert detect_stalks(cloud, StalkParams.improved(), levelled=True).stalks == []


@pytest.mark.slow
def test_a_small_clumps_twin_scene_gains_stalks_and_keeps_precision(tmp_path) -> None:
    """A twin scene at scale 0.25 with a clump at every plant: the split and the short-stalk
    rule find more of its stalks than the default set without them, with few false ones."""
    from pipeline.stalks.bench import evaluate_discrete
    from pipeline.twin.generate import generate_dataset
    from pipeline.twin.params import FieldParams, TwinParams

    params = TwinParams(field=FieldParams(clump_probability=1.0))
    ds = generate_dataset(tmp_path / "twin", "flash", 7, frames=3, scale=0.25, stereo=False,
                          params=params)  # fmt: skip
    new = StalkParams.improved()
    old = new.model_copy(
        update={
            "slices": new.slices.model_copy(update={"circle_split": None}),
            "short_min_inliers": 0,
            "dedupe_fitted_m": 0.0,
        }
    )
    with_split = evaluate_discrete([ds], new, stitching="poses").scores
    without = evaluate_discrete([ds], old, stitching="poses").scores
    assert with_split.tp > without.tp
    assert with_split.precision >= 0.9
