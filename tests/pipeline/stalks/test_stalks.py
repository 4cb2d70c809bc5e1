"""Pipeline B on hand-made clouds (pipeline.stalks.detect, pipeline.stalks.fit)."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.evaluate import Truth, TruthStalk, match_stalks
from pipeline.stalks.detect import detect_stalks, find_stalk_lines
from pipeline.stalks.fit import CloudIndex, near_paths
from pipeline.stalks.level import level_transform
from pipeline.stalks.params import PARAMETER_SETS, StalkParams

BROWN = (120, 90, 50)


def stalk_points(x, y, lean_rad, azimuth, rng, n=12000, r=0.01, h=0.9):
    """The camera-facing half (-y side) of a stalk of radius ``r`` leaning ``lean_rad``."""
    t = rng.uniform(-np.pi, 0.0, n)
    z = rng.uniform(0.0, h, n)
    shift = np.tan(lean_rad) * z
    return np.column_stack(
        [
            x + r * np.cos(t) + shift * np.cos(azimuth),
            y + r * np.sin(t) + shift * np.sin(azimuth),
            z,
        ]
    )


def scene(stalks, rng, leaf=None, ground=True):
    """A levelled cloud: brown ground at z = 0, green stalks, optionally a flat vertical leaf."""
    parts = [stalk_points(*s, rng) for s in stalks]
    if leaf is not None:  # a 4 cm wide vertical blade facing -y, from the ground up
        n = 10000
        parts.append(
            np.column_stack(
                [
                    rng.uniform(leaf[0] - 0.02, leaf[0] + 0.02, n),
                    leaf[1] + rng.normal(0, 0.0005, n),
                    rng.uniform(0.0, 0.7, n),
                ]
            )
        )
    rgb = [np.tile((60, 160, 60), (len(p), 1)) for p in parts]
    if ground:
        g = np.column_stack(
            [rng.uniform(-0.3, 1.0, 120000), rng.uniform(-0.3, 0.3, 120000), np.zeros(120000)]
        )
        g[:, 2] += rng.normal(0, 0.002, len(g))
        parts.append(g)
        rgb.append(np.tile(BROWN, (len(g), 1)))
    return PointCloud(np.concatenate(parts), np.concatenate(rgb).astype(np.uint8))


def truth_of(stalks, h=0.9):
    out = []
    for i, (x, y, lean, az) in enumerate(stalks):
        top = (x + np.tan(lean) * h * np.cos(az), y + np.tan(lean) * h * np.sin(az), h)
        out.append(TruthStalk(id=i, base=(x, y, 0.0), top=top, radius=0.01, visible_points=500))
    return Truth(stalks=out, window_m=(0.05, 0.65))


def random_pose(rng):
    """A camera-like rigid transform: tilted, turned and shifted."""
    a, b = rng.uniform(0.1, 0.3, 2)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3] = rz @ rx
    t[:3, 3] = rng.uniform(-1, 1, 3)
    return t


VERTICAL = [(0.0, 0.0, 0.0, 0.0), (0.15, 0.02, 0.0, 0.0), (0.4, -0.03, 0.0, 0.0)]
LEANING = [(0.0, 0.0, 0.17, 0.0), (0.25, 0.0, 0.17, 2.0), (0.5, 0.0, 0.1, -1.0)]


@pytest.mark.parametrize("name", ["published", "default"])
def test_vertical_cylinders_found_in_an_unlevelled_cloud(name: str) -> None:
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    cloud = scene(VERTICAL, rng).transformed(pose)
    res = detect_stalks(cloud, PARAMETER_SETS[name](), up=pose[:3, 2])
    assert res.pipeline == "stalks" and set(res.timings_s) >= {"level", "normals", "slices"}
    # Reported in the input frame: score against the truth moved into that frame.
    truth = truth_of(VERTICAL).transformed(pose, frame="input")
    s = match_stalks(res.stalks, truth).scores
    assert (s.tp, s.fp, s.fn) == (3, 0, 0)
    if name == "default":
        assert all(st.radius == pytest.approx(0.01, abs=0.002) for st in res.stalks)


@pytest.mark.parametrize("name", ["published", "default"])
def test_leaning_stalks_up_to_017_rad(name: str) -> None:
    rng = np.random.default_rng(1)
    res = detect_stalks(scene(LEANING, rng), PARAMETER_SETS[name](), levelled=True)
    s = match_stalks(res.stalks, truth_of(LEANING)).scores
    assert (s.tp, s.fp, s.fn) == (3, 0, 0)


def test_vertical_leaf_near_the_ground() -> None:
    """As the thesis predicts (Figure 6.7), the published method takes a vertical leaf that
    reaches the ground for a stalk; the cylinder check of the default set rejects it."""
    rng = np.random.default_rng(2)
    cloud = scene(VERTICAL, rng, leaf=(0.7, 0.0))
    truth = truth_of(VERTICAL)
    published = detect_stalks(cloud, StalkParams.published(), levelled=True)
    s = match_stalks(published.stalks, truth).scores
    assert (s.tp, s.fp) == (3, 1)
    improved = detect_stalks(cloud, StalkParams.improved(), levelled=True)
    s = match_stalks(improved.stalks, truth).scores
    assert (s.tp, s.fp) == (3, 0)


def test_ground_only_gives_no_stalks() -> None:
    rng = np.random.default_rng(3)
    res = detect_stalks(scene([], rng), StalkParams.improved(), levelled=True)
    assert res.stalks == [] and res.reason


def test_no_ground_fallback_and_error() -> None:
    rng = np.random.default_rng(4)
    stalks_only = scene(VERTICAL, rng, ground=False)
    # No brown points and no ground plane: with --up the lowest points become the ground
    # (here the stalks' feet, at z = 0).
    t = level_transform(stalks_only, up=(0, 0, 1))
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=0.02)
    assert abs(t[2, 3]) < 0.01
    res = detect_stalks(stalks_only, StalkParams.improved(), up=(0, 0, 1))
    assert match_stalks(res.stalks, truth_of(VERTICAL)).scores.tp == 3
    blob = PointCloud(rng.normal(0, 0.3, (5000, 3)))
    with pytest.raises(StalkbotError, match="--up"):
        detect_stalks(blob)
    with pytest.raises(StalkbotError, match="zero"):
        level_transform(blob, up=(0, 0, 0))


def test_line_search_on_centroids() -> None:
    # A leaning chain of 6 centroids, a second chain leaning too far for the cone, clutter.
    z = 0.1 + 0.1 * np.arange(6)
    good = np.column_stack([0.1 * z, np.zeros(6), z])
    steep = np.column_stack([1.0 + 0.5 * z, np.zeros(6), z])
    clutter = np.array([[0.5, 0.5, 0.1], [0.52, 0.5, 0.3]])
    cents = np.concatenate([good, steep, clutter])
    sidx = np.concatenate([np.arange(6), np.arange(6), [0, 2]])
    lines = find_stalk_lines(cents, sidx, StalkParams())
    assert len(lines) == 1
    assert list(lines[0].inliers) == list(range(6))
    # The slice-1 centroid of the found stalk is not reused as a base.
    assert find_stalk_lines(cents[1:6], sidx[1:6], StalkParams()) != []
    assert find_stalk_lines(np.empty((0, 3)), [], StalkParams()) == []


def test_best_first_line_search_in_a_clump() -> None:
    """Two stalks 2.5 cm apart: A upright with 12 centroids, B leaning away and seen only low.
    Bottom-up (as published) B's base, reached first, takes A's upper centroids into a hybrid
    line and leaves A only its lower half; best-first accepts A's 12-centroid line first."""
    z = 0.05 + 0.05 * np.arange(12)
    a = np.column_stack([np.zeros(12), np.zeros(12), z])
    b = np.column_stack([-0.025 - 0.02 * z[:6], np.zeros(6), z[:6]])
    cents, sidx = np.concatenate([b, a]), np.concatenate([np.arange(6), np.arange(12)])
    common = {"min_inliers": 5, "base_slices": 6, "msac": True, "refit_line": True}
    bottom_up = find_stalk_lines(cents, sidx, StalkParams(**common, refit_inlier_m=0.01))
    assert sorted(len(line.inliers) for line in bottom_up) == [6, 9]  # hybrid + A's lower half
    best = find_stalk_lines(
        cents, sidx, StalkParams(**common, refit_inlier_m=0.01, best_first=True)
    )
    assert [list(line.inliers) for line in best] == [list(range(6, 18)), list(range(6))]


def test_default_set_reports_the_axis_not_the_visible_surface() -> None:
    """The centroids lie on the camera-facing surface, a radius (1 cm) in front of the axis;
    the default set reports the fitted cylinder's axis instead."""
    rng = np.random.default_rng(5)
    truth = truth_of(VERTICAL)
    for axis, tol in [(True, 0.003), (False, 0.02)]:
        p = StalkParams.improved().model_copy(update={"report_axis": axis})
        ev = match_stalks(detect_stalks(scene(VERTICAL, rng), p, levelled=True).stalks, truth)
        assert ev.scores.tp == 3
        offsets = [m.distance_m for m in ev.matches]
        assert max(offsets) < tol and (axis or min(offsets) > 0.005), offsets


def test_near_paths_keeps_every_point_near_a_path() -> None:
    """The cylinder check's index keeps a superset of the points within the radius of some
    stalk's x-y path, and drops most of the rest."""
    rng = np.random.default_rng(6)
    xy = rng.uniform(-1, 1, (100_000, 2))
    start = rng.uniform(-1.1, 1.1, (30, 2))
    paths = np.stack([start, start + rng.normal(0, 0.1, (30, 2))], axis=1)
    r = 0.025
    kept = near_paths(xy, paths, r)
    a, d = paths[:, None, 0], paths[:, None, 1] - paths[:, None, 0]
    t = np.clip(((xy[None] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    near = (np.linalg.norm(xy[None] - (a + t[..., None] * d), axis=-1) <= r).any(axis=0)
    assert near.sum() > 1000 and not (near & ~kept).any()
    assert kept.sum() < 4 * near.sum() < len(xy)
    assert not near_paths(xy, paths[:0], r).any()


def test_the_cloud_index_finds_exactly_the_points_near_a_segment() -> None:
    """Against brute force, ascending, for leaning and vertical segments, a row along x or y,
    and a segment beside every point."""
    rng = np.random.default_rng(8)
    for row_axis in (0, 1):
        xyz = rng.uniform([0, 0, 0], [0.4, 0.4, 1.5], (60_000, 3))
        xyz[:, row_axis] *= 5.0  # the row: 2 m long
        index = CloudIndex(PointCloud(xyz))
        ends = [((0.2, 0.2, 0.0), (0.2, 0.2, 1.2)), ((0.1, 0.3, 0.1), (0.35, 0.15, 1.0)),
                ((5.0, 5.0, 0.0), (5.0, 5.0, 1.0))]  # fmt: skip
        for base, top in ends:
            b, t = np.array(base), np.array(top)
            d = t - b
            s = np.clip((xyz - b) @ d / (d @ d), 0.0, 1.0)
            want = np.flatnonzero(np.linalg.norm(xyz - b - s[:, None] * d, axis=1) <= 0.025)
            np.testing.assert_array_equal(index.near_segment(b, t, 0.025), want)
    empty = CloudIndex(PointCloud(np.empty((0, 3))))
    assert len(empty.near_segment(np.zeros(3), np.ones(3), 0.025)) == 0


def test_parameter_sets_round_trip() -> None:
    for make in PARAMETER_SETS.values():
        p = make()
        assert StalkParams.model_validate_json(p.model_dump_json()) == p
    assert StalkParams.published().slices.alpha == 40.0
    assert StalkParams.published().cone_angle_rad == 0.2


@pytest.mark.slow
def test_real_maize_stems(shared_data: Path) -> None:
    """Label3DMaize S2: single real maize shoots scanned by hand (millimetres, roughly y-up,
    stem = label 1, no ground). Only the V12 shoots have stems long enough for the method
    (the default set's 5 centroids 0.05 m apart need ~0.3 m of stem, the published set's 4
    0.1 m apart ~0.4 m); the V3-V9 stems are 5-25 cm. With +y as
    the vertical (within 0.2 rad, SOURCE.md), no ground is found, the lowest points become the
    ground, and the default set finds the stem of v-12-2 (1.0 m), with the radius of its
    labelled points, and nothing else in any shoot."""
    folder = shared_data / "maize_label3dmaize" / "S2" / "3-Fine"
    files = sorted(folder.glob("*.txt"))
    assert len(files) == 12, f"the 12 Label3DMaize S2 shoots are not all in {folder}"
    p = StalkParams.improved()
    p.ground.max_tilt_rad = 0.2
    found, wrong = [], 0
    for f in files:
        a = np.loadtxt(f)
        xyz, stem = a[:, :3] / 1000.0, a[:, 3] == 1
        mean = xyz[stem].mean(axis=0)
        axis = np.linalg.svd(xyz[stem] - mean)[2][0]
        axis = axis if axis[1] > 0 else -axis
        s = (xyz[stem] - mean) @ axis
        # the labelled stem's own radius: its points' median distance from its axis
        off = xyz[stem] - mean
        radius = float(np.median(np.linalg.norm(off - np.outer(s, axis), axis=1)))
        truth = Truth(
            up=(0.0, 1.0, 0.0),
            stalks=[
                TruthStalk(
                    id=0,
                    base=tuple(mean + s.min() * axis),
                    top=tuple(mean + s.max() * axis),
                    radius=0.01,
                    visible_points=int(stem.sum()),
                )
            ],
        )
        res = detect_stalks(PointCloud(xyz), p, up=(0.0, 1.0, 0.0))
        ev = match_stalks(res.stalks, truth)
        wrong += ev.scores.fp
        if ev.scores.tp:
            found.append((f.stem, res.stalks[ev.matches[0].detection].radius, radius))
    print(f"maize S2: stems found in {len(found)} of {len(files)} shoots: {found}")
    assert wrong == 0
    assert [name for name, *_ in found] == ["v-12-2-l-r"]
    # Measured: 13.0 mm fitted, 13.0 mm from the labelled points (the stem widens from about
    # 10 mm at its base to 16 mm at its top, so 15 % is a loose tolerance for the fit)
    _, fitted, labelled = found[0]
    assert fitted == pytest.approx(labelled, rel=0.15)
