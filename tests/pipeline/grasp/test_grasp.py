"""Pipeline C (grasp points, thesis chapter 7): hand-made clouds for each step, twin s7 scenes
for the whole pipeline."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.grasp import (
    GraspParams,
    ReachCylinder,
    ReachSphere,
    detect_grasp_points,
    detect_grasp_points_in_frames,
    group_into_stalks,
    level_basis,
    mean_brightness,
    order_for_planner,
    preset,
    prune,
    refine_centroids,
    up_from_pose,
)

STALK_RGB = (150, 190, 90)
LEAF_RGB = (75, 95, 45)  # passes the colour threshold but darker than a stalk
UP_CAM = (0.0, -1.0, 0.0)  # OpenCV camera frame on a level mast


def stalk_points(
    rng: np.random.Generator, x: float, depth: float, n: int, radius: float = 0.012
) -> np.ndarray:
    """The camera-facing half of a vertical cylinder at (x, depth) in a camera frame."""
    th = rng.uniform(-np.pi / 2 - 1.2, -np.pi / 2 + 1.2, n)
    h = rng.uniform(-0.15, 0.15, n)
    return np.column_stack([x + radius * np.cos(th), h, depth + radius * np.sin(th)])


def scene(seed: int = 0) -> tuple[PointCloud, np.ndarray, list[float]]:
    """Three bright stalks and dark sloping leaves; labels 1000+i stalks, 2 leaves."""
    rng = np.random.default_rng(seed)
    xs = [-0.12, 0.0, 0.13]
    parts, cols, labels = [], [], []
    for i, x in enumerate(xs):
        p = stalk_points(rng, x, 0.35, 8000)
        parts.append(p)
        cols.append(np.tile(STALK_RGB, (len(p), 1)) + rng.integers(-10, 10, (len(p), 3)))
        labels.append(np.full(len(p), 1000 + i))
    for _ in range(6):
        a, b = rng.uniform(0, 0.12, 6000), rng.uniform(0, 0.04, 6000)
        c = np.array([rng.uniform(-0.15, 0.1), rng.uniform(-0.12, 0.1), rng.uniform(0.3, 0.4)])
        d1 = np.array([1.0, 0.0, 0.3]) / np.hypot(1.0, 0.3)
        d2 = np.array([0.0, 0.6, 0.8])  # slopes: normal far from horizontal
        p = c + a[:, None] * d1 + b[:, None] * d2
        parts.append(p)
        cols.append(np.tile(LEAF_RGB, (len(p), 1)) + rng.integers(-5, 5, (len(p), 3)))
        labels.append(np.full(len(p), 2))
    # Dark background the colour test must remove.
    bg = rng.uniform([-0.3, -0.15, 0.5], [0.3, 0.15, 0.9], (20000, 3))
    parts.append(bg)
    cols.append(rng.integers(0, 60, (len(bg), 3)))
    labels.append(np.zeros(len(bg), dtype=np.int64))
    rgb = np.clip(np.concatenate(cols), 0, 255).astype(np.uint8)
    return PointCloud(np.concatenate(parts), rgb), np.concatenate(labels), xs


def test_params_defaults_are_table_7_1_and_round_trip() -> None:
    p = GraspParams()
    assert (p.n_slices, p.step_m, p.max_normal_up, p.color_min_rgb) == (6, 0.1, 0.2, (70, 80, 40))
    assert (p.neighbor_radius_m, p.normal_radius_m) == (0.01, 0.01)
    assert (p.hotspot_factor, p.noise_factor) == (100.0, 200.0)
    assert preset("thesis") == p
    for q in (
        p,
        preset("tuned"),
        p.model_copy(update={"reach": ReachSphere(center_m=(0, 0, 0.3), radius_m=0.5)}),
    ):
        assert GraspParams.model_validate_json(q.model_dump_json()) == q


def test_params_validation() -> None:
    with pytest.raises(ValueError, match="hotspot_factor"):
        GraspParams(hotspot_factor=300, noise_factor=200)
    with pytest.raises(ValueError, match="RGB"):
        GraspParams(color_min_rgb=(70, 300, 40))
    with pytest.raises(ValueError, match="color_max_rgb"):
        GraspParams(color_max_rgb=(60, 255, 255))
    with pytest.raises(ValueError, match="z_min_m"):
        ReachCylinder(center_m=(0, 0, 0), radius_m=0.5, z_min_m=0.5, z_max_m=0.1)
    with pytest.raises(StalkbotError, match="preset"):
        preset("fast")


def test_level_basis_and_up_from_pose() -> None:
    for up in ([0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.3, -0.9, 0.1]):
        u = np.asarray(up) / np.linalg.norm(up)
        b = level_basis(u)
        np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(b) == pytest.approx(1.0)
        np.testing.assert_allclose(b[2], u)
    # A level camera looking along world +y with OpenCV axes: world up is camera -y.
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    np.testing.assert_allclose(up_from_pose(pose), [0.0, -1.0, 0.0], atol=1e-12)


def test_pruning_removes_dark_points_and_sloping_leaves() -> None:
    cloud, labels, _ = scene()
    pr = prune(cloud, GraspParams(), up=UP_CAM)
    color_labels = labels[pr.color_kept]
    assert not (color_labels == 0).any(), "dark background must go"
    assert (color_labels >= 1000).sum() == (labels >= 1000).sum(), "bright stalks must stay"
    kept_labels = labels[pr.kept]
    # Sloping leaves go almost entirely; most stalk points (horizontal normals) stay.
    assert (kept_labels == 2).sum() < 0.05 * (labels == 2).sum()
    assert (kept_labels >= 1000).sum() > 0.8 * (labels >= 1000).sum()
    assert pr.counts["input"] == len(cloud) >= pr.counts["color"] >= pr.counts["normals"]


def test_reach_pruning() -> None:
    cloud, labels, xs = scene()
    sphere = ReachSphere(center_m=(xs[0], 0.0, 0.35), radius_m=0.06)
    pr = prune(cloud, GraspParams(reach=sphere), up=UP_CAM)
    ids = set(np.unique(labels[pr.kept]).tolist())
    assert ids <= {1000, 2}
    cyl = ReachCylinder(center_m=(xs[2], 0.0, 0.35), radius_m=0.05, z_min_m=-0.05, z_max_m=0.05)
    pr = prune(cloud, GraspParams(reach=cyl), up=UP_CAM)
    assert set(np.unique(labels[pr.kept]).tolist()) <= {1002, 2}
    # Heights are along up: camera y from -0.05 to 0.05.
    assert np.abs(pr.cloud.xyz[:, 1]).max() <= 0.05 + 1e-9
    # A reachability callable prunes when no volume is given.
    pr = prune(cloud, GraspParams(), up=UP_CAM, reachable=lambda p: p[:, 0] > 0.06)
    assert (pr.cloud.xyz[:, 0] > 0.06).all()


def test_grasp_points_lie_on_the_stalks() -> None:
    cloud, _, xs = scene()
    res = detect_grasp_points(cloud, GraspParams(), up=UP_CAM)
    assert res.reason is None
    pts = np.array([g.position for g in res.grasp_points])
    offsets = np.abs(pts[:, :1] - np.asarray(xs)[None, :]).min(axis=1)
    assert (offsets < 0.012).all()
    assert np.all(np.abs(pts[:, 2] - 0.35) < 0.02)
    # One stalk per true stalk, each grasp point numbered with its stalk.
    assert len(res.stalks) == 3
    for g in res.grasp_points:
        s = res.stalks[g.stalk]
        assert abs(s.base[0] - g.position[0]) < 0.02
    assert {"prune_color", "normals", "slices", "refine", "group"} <= res.timings_s.keys()
    # Requiring stalks of several centroids keeps those and renumbers them.
    sizes = np.bincount([g.stalk for g in res.grasp_points])
    big = detect_grasp_points(cloud, GraspParams(min_group_size=int(sizes.max())), up=UP_CAM)
    assert len(big.grasp_points) == int(sizes[sizes == sizes.max()].sum())
    assert {g.stalk for g in big.grasp_points} == set(range(len(big.stalks)))


def test_refinement_moves_a_centroid_between_stalk_and_leaf_onto_the_stalk() -> None:
    rng = np.random.default_rng(3)
    stalk = stalk_points(rng, 0.0, 0.35, 12000)
    # A leaf blade leaving the stalk's side at x = 12 mm, sloping down and outwards (its
    # normal is far from horizontal), at a similar point density; darker than the stalk.
    s_, w_ = rng.uniform(0.0, 0.1, 4000), rng.uniform(-0.02, 0.02, 4000)
    leaf = np.column_stack([0.012 + 0.8 * s_, 0.6 * s_, 0.35 + w_])
    xyz = np.vstack([stalk, leaf])
    rgb = np.vstack([np.tile(STALK_RGB, (len(stalk), 1)), np.tile(LEAF_RGB, (len(leaf), 1))])
    cloud = PointCloud(xyz, rgb.astype(np.uint8))
    params = GraspParams()
    pr = prune(cloud, params, up=UP_CAM)
    reference = mean_brightness(pr.stage(params.mean_color_of))
    # Where a histogram region spanning the stalk and the leaf's root puts its centroid:
    # 7 mm outside the stalk surface, beside the leaf's root.
    between = np.array([[0.018, 0.0, 0.343]])
    ref = refine_centroids(
        between, pr.stage(params.neighbors_in), params, reference_brightness=reference
    )
    assert ref.keep[0]
    axis_offset = np.hypot(ref.positions[0, 0], ref.positions[0, 2] - 0.35)
    assert axis_offset < 0.012 + 0.004, ref.positions
    # A centroid out on the leaf has dark neighbours (or none left): rejected.
    on_leaf = refine_centroids(
        [[0.06, 0.06, 0.35]], pr.stage("color"), params, reference_brightness=reference
    )
    assert not on_leaf.keep[0]
    # No neighbours at all: rejected, not moved.
    lonely = refine_centroids([[1.0, 1.0, 1.0]], cloud, params)
    assert not lonely.keep[0] and lonely.n_neighbors[0] == 0
    np.testing.assert_allclose(lonely.positions[0], [1.0, 1.0, 1.0])


def test_grouping_chains_vertical_centroids_and_keeps_neighbours_apart() -> None:
    up = np.array([0.0, 0.0, 1.0])
    pts = np.array(
        [[0.0, 0.0, 0.1], [0.005, 0.0, 0.2], [0.01, 0.0, 0.3],  # stalk A
         [0.08, 0.0, 0.1], [0.08, 0.005, 0.2],  # stalk B, 8 cm away
         [0.3, 0.0, 0.5]]  # alone
    )  # fmt: skip
    slices = np.array([0, 1, 2, 0, 1, 4])
    labels, stalks = group_into_stalks(pts, slices, GraspParams(), up=up)
    assert labels.tolist() == [0, 0, 0, 1, 1, 2]
    assert len(stalks) == 3
    np.testing.assert_allclose(stalks[0].base, [0.0, 0.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(stalks[0].top, [0.01, 0.0, 0.3], atol=1e-9)
    assert stalks[2].top[2] - stalks[2].base[2] == pytest.approx(0.2)
    # Same slice never links, however close.
    labels, _ = group_into_stalks(pts[:2], np.array([0, 0]), GraspParams(), up=up)
    assert labels.tolist() == [0, 1]


def test_planner_order_reachable_first_then_nearest() -> None:
    pos = np.array([[0.5, 0, 0], [0.1, 0, 0], [0.3, 0, 0], [0.2, 0, 0]])
    reach = np.array([True, False, True, True])
    assert order_for_planner(pos, reach, np.zeros(3)).tolist() == [3, 2, 0, 1]
    assert order_for_planner(pos, None, np.zeros(3)).tolist() == [1, 3, 2, 0]
    cloud, _, _ = scene()
    # The reach volume prunes (here nothing); the callable flags each grasp point.
    big = GraspParams(reach=ReachSphere(center_m=(0.0, 0.0, 0.35), radius_m=1.0))
    res = detect_grasp_points(cloud, big, up=UP_CAM, reachable=lambda p: p[:, 0] > 0.05)
    flags = [g.reachable for g in res.grasp_points]
    assert flags == sorted(flags, reverse=True) and any(flags) and not all(flags)
    assert all(g.reachable == (g.position[0] > 0.05) for g in res.grasp_points)


def test_everything_pruned_gives_an_empty_result_with_a_reason() -> None:
    cloud, labels, _ = scene()
    dark = cloud.select(labels == 0)
    res = detect_grasp_points(dark, GraspParams(), up=UP_CAM)
    assert res.grasp_points == [] and res.stalks == []
    assert "darker than RGB (70, 80, 40)" in (res.reason or "")
    far = GraspParams(reach=ReachSphere(center_m=(5.0, 5.0, 5.0), radius_m=0.5))
    res = detect_grasp_points(cloud, far, up=UP_CAM)
    assert res.grasp_points == [] and "outside the arm's reach" in (res.reason or "")
    # Only sloping bright leaves: the normal test removes them all.
    leaves = cloud.select(labels == 2)
    res = detect_grasp_points(leaves, GraspParams(max_normal_up=0.05), up=UP_CAM)
    assert res.grasp_points == [] and res.reason is not None


def test_bad_inputs_are_user_errors() -> None:
    cloud, _, _ = scene()
    with pytest.raises(StalkbotError, match="up vector"):
        detect_grasp_points(cloud, up=(0, 0, 0))
    # A cloud without colour is no error: the colour tests are skipped, with a warning.
    res = detect_grasp_points(PointCloud(cloud.xyz), up=UP_CAM)
    assert any("no colour" in w for w in res.model_extra["warnings"])


# --- twin s7 scenes ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def s7(tmp_path_factory: pytest.TempPathFactory):  # -> pipeline.twin.TwinDataset
    from pipeline.twin import generate_dataset, variant_params

    # A small mast-camera dataset (3 frames at quarter resolution) keeps the test quick. The
    # field without issue 16's hard cases: half its standing leaves are pale enough to pass the
    # colour tests, which these tests (of the thesis's colour pruning and the thesis's set's
    # precision) are not about; bench grasp measures them per variant.
    out = tmp_path_factory.mktemp("twin") / "s7"
    return generate_dataset(
        out, "s7", 5, frames=3, scale=0.25, stereo=False, params=variant_params("baseline")
    )


@pytest.mark.slow
def _share(mask: np.ndarray, kept: np.ndarray) -> float:
    """Share of the points in ``mask`` whose indices are in ``kept``."""
    return float(np.isin(np.flatnonzero(mask), kept).mean())


def test_twin_colour_and_normal_pruning_remove_what_they_should(s7) -> None:
    frame = s7.frames[0]
    cloud, labels = frame.cloud(), frame.labels()
    pr = prune(cloud, GraspParams(), up=up_from_pose(frame.odometry))
    stalk, leaf = labels >= 1000, labels == 2
    # Colour (Table 7.1's RGB >= (70, 80, 40)): most leaf points go (the flash still lights
    # near leaves brightly), most stalk points stay.
    assert _share(leaf, pr.color_kept) < 0.35
    assert _share(stalk, pr.color_kept) > 0.5
    # Normals (|n . up| <= 0.2), on their own (colour test off, near points only): most stalk
    # surface stays, a much larger share of the leaf points goes.
    near = cloud.xyz[:, 2] < 0.7
    alone = prune(
        cloud.select(near), GraspParams(color_min_rgb=(0, 0, 0)), up=up_from_pose(frame.odometry)
    )
    lab = labels[near]
    leaf_kept = _share(lab == 2, alone.kept)
    stalk_kept = _share(lab >= 1000, alone.kept)
    assert stalk_kept > 0.65
    assert leaf_kept < stalk_kept - 0.2


@pytest.mark.slow
@pytest.mark.parametrize("name", ["thesis", "tuned"])
def test_twin_grasp_points_lie_on_true_stalks(s7, name: str) -> None:
    from pipeline.evaluate import score_grasp_points

    clouds = [f.cloud() for f in s7.frames]
    odometry = np.stack([f.odometry for f in s7.frames])
    # Reach: 0.4 m around a point 0.35 m in front of the last camera (the row).
    params = preset(name).model_copy(
        update={"reach": ReachSphere(center_m=(0.0, 0.0, 0.35), radius_m=0.4)}
    )
    res = detect_grasp_points_in_frames(clouds, odometry, params, reach_frame=-1)
    truth = s7.truth.transformed(np.linalg.inv(s7.frames[0].pose), frame="camera0")
    ev = score_grasp_points(res.grasp_points, truth)
    assert len(res.grasp_points) >= 2
    assert ev.precision >= 0.95, ev
    assert all(g.reachable for g in res.grasp_points)
    assert all(0 <= g.stalk < len(res.stalks) for g in res.grasp_points)
    # All reachable here, so nearest the last camera (the arm's mast) first; the stitching's
    # pose of that camera differs from the true one by millimetres.
    cam = (np.linalg.inv(s7.frames[0].pose) @ s7.frames[-1].pose)[:3, 3]
    d = np.linalg.norm(np.array([g.position for g in res.grasp_points]) - cam, axis=1)
    assert np.all(np.diff(d) >= -0.01)


def frames_of(cloud: PointCloud, n: int = 3) -> tuple[list[PointCloud], np.ndarray]:
    """``cloud`` seen from a camera moving 5 cm to its right per frame (exact odometry)."""
    poses = np.stack([np.eye(4)] * n)
    poses[:, 0, 3] = 0.05 * np.arange(n)
    return [cloud.transformed(np.linalg.inv(t)) for t in poses], poses


def test_frames_reach_is_in_the_reach_frame_and_refused_pairs_fall_back() -> None:
    cloud, _, xs = scene()
    frames, poses = frames_of(cloud)
    # A sphere around the third stalk, given in the last camera's frame (x shifted by 0.1 m).
    sphere = ReachSphere(center_m=(xs[2] - 0.1, 0.0, 0.35), radius_m=0.05)
    params = GraspParams(reach=sphere, frame_max_depth_m=0.7, voxel_m=0.002)
    res = detect_grasp_points_in_frames(frames, poses, params, up=UP_CAM, reach_frame=-1)
    pairs = res.model_extra["stitch_pairs"]
    assert [p["index"] for p in pairs] == [1, 2]
    # The odometry is exact here: a pair either improves on it or keeps it, and says which.
    kept = [p for p in pairs if not p["accepted"]]
    assert len(res.model_extra["stitch_notes"]) == len(kept)
    assert res.grasp_points
    assert all(abs(g.position[0] - xs[2]) < 0.012 for g in res.grasp_points)
    # A frame with almost nothing in it cannot be registered: it is placed by odometry.
    frames[1] = frames[1].select(np.arange(2))
    res = detect_grasp_points_in_frames(frames, poses, params, up=UP_CAM, reach_frame=-1)
    notes = res.model_extra["stitch_notes"]
    assert len(notes) == 2 and all("kept the odometry" in n for n in notes)
    assert not any(p["accepted"] for p in res.model_extra["stitch_pairs"])
    assert all(abs(g.position[0] - xs[2]) < 0.012 for g in res.grasp_points)
    with pytest.raises(StalkbotError, match="odometry"):
        detect_grasp_points_in_frames(frames, poses[:2], params, up=UP_CAM)
    # Frames with nothing bright: an empty result that says so.
    dark = [f.with_rgb(np.zeros((len(f), 3), np.uint8)) for f in frames]
    res = detect_grasp_points_in_frames(dark, poses, params, up=UP_CAM)
    assert res.grasp_points == [] and "passes the colour test" in (res.reason or "")
    with pytest.raises(StalkbotError, match="reach_frame"):
        detect_grasp_points_in_frames(frames, poses, params, up=UP_CAM, reach_frame=3)


def test_grasp_points_move_from_the_surface_onto_the_axis() -> None:
    """The visible half of a 15 mm stalk: the surface point goes to the axis (gripper centre)."""
    from pipeline.grasp.params import GraspParams
    from pipeline.grasp.steps import onto_axis

    rng = np.random.default_rng(5)
    radius, axis_xy = 0.015, np.array([0.1, 0.4])
    theta = rng.uniform(-np.pi / 2 - 1.2, -np.pi / 2 + 1.2, 3000)  # facing a camera at -y
    z = rng.uniform(0.8, 1.0, 3000)
    normals = np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    xyz = np.column_stack([axis_xy + radius * normals[:, :2], z])
    xyz[:, :2] += rng.normal(0, 0.0005, (3000, 2))
    cloud = PointCloud(xyz, normals=normals)
    surface = np.array([[axis_xy[0], axis_xy[1] - radius, 0.9]])
    tuned = GraspParams.tuned()
    moved = onto_axis(surface, cloud, tuned)
    assert np.linalg.norm(moved[0, :2] - axis_xy) < 0.002
    assert moved[0, 2] == pytest.approx(0.9)
    # The thesis's set keeps the surface centroid; a flat patch falls back to the default radius.
    assert np.array_equal(onto_axis(surface, cloud, GraspParams.published()), surface)
    flat = PointCloud(xyz * [1, 0, 1] + [0, 0.385, 0], normals=np.tile([0.0, -1.0, 0.0], (3000, 1)))
    on_flat = onto_axis(surface, flat, tuned)
    assert on_flat[0, 1] - surface[0, 1] == pytest.approx(tuned.axis_default_radius_m, abs=1e-3)
