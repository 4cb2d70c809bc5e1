"""The grasp-point check (pipeline/grasp/check.py): hand-made stalks, leaves and clump gaps with
a known answer, and the check inside pipeline C."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.frontend.normals import estimate_normals
from pipeline.grasp import GraspParams, detect_grasp_points, level_basis
from pipeline.grasp.check import check_grasp_points, fit_local
from pipeline.grasp.params import GraspCheckParams

STALK_RGB = (150, 190, 90)
LEAF_RGB = (70, 110, 40)  # a leaf's red/green (0.64) is below a stalk's (0.79)
UP = np.array([0.0, 0.0, 1.0])  # these clouds are levelled: +z up
VIEW = np.array([0.0, -0.35, 0.15])  # the camera


def stalk(
    rng: np.random.Generator, x: float, radius: float, n: int = 3000, *, y: float = 0.0,
    half_arc: float = 1.3, noise_m: float = 0.0005,
) -> np.ndarray:  # fmt: skip
    """The camera-facing arc (``half_arc`` rad either side) of a vertical cylinder at (x, y),
    0.3 m tall, with ``noise_m`` of radial noise."""
    th = rng.uniform(-np.pi / 2 - half_arc, -np.pi / 2 + half_arc, n)
    r = radius + rng.normal(0.0, noise_m, n)
    return np.column_stack([x + r * np.cos(th), y + r * np.sin(th), rng.uniform(0.0, 0.3, n)])


def leaf(rng: np.random.Generator, x: float, y: float, n: int = 3000) -> np.ndarray:
    """A vertical blade 4 cm wide facing the camera (its plane y = const), 0.3 m tall."""
    return np.column_stack(
        [x + rng.uniform(-0.02, 0.02, n), y + rng.normal(0.0, 0.0005, n), rng.uniform(0, 0.3, n)]
    )


def cloud_of(parts: list[np.ndarray], colours: list[tuple[int, int, int]]) -> PointCloud:
    xyz = np.concatenate(parts)
    rgb = np.concatenate([np.tile(c, (len(p), 1)) for p, c in zip(parts, colours, strict=True)])
    cam = PointCloud(xyz - VIEW, rgb.astype(np.uint8))
    # Normals face the camera (at the origin of this shifted copy), as the pipeline's do.
    with_n = estimate_normals(cam, radius_m=0.01, k=30)
    return PointCloud(xyz, with_n.rgb, with_n.normals)


def run(cloud: PointCloud, points: list[tuple[float, float, float]], **kw: object):
    pos = np.array(points, dtype=np.float64)
    n = len(pos)
    params = GraspCheckParams(**kw)  # type: ignore[arg-type]
    groups, slices = np.arange(n), np.zeros(n, dtype=np.int64)
    return check_grasp_points(pos, groups, slices, cloud, level_basis(UP), params, VIEW[None])


def test_a_stalk_passes_and_its_axis_and_radius_are_fitted() -> None:
    rng = np.random.default_rng(0)
    cloud = cloud_of([stalk(rng, 0.0, 0.012)], [STALK_RGB])
    out = run(cloud, [(0.002, -0.008, 0.15)])  # a little off the axis, towards the camera
    assert out.reasons == [None]
    assert out.confidence[0] > 0.75
    f = out.fits[0]
    assert f is not None and f.radius_m == pytest.approx(0.012, abs=0.001)
    assert np.hypot(*f.center) < 0.0015


def test_a_leaf_beside_a_stalk_is_dropped_with_the_reason() -> None:
    rng = np.random.default_rng(1)
    # A blade standing 3 cm in front of a stalk's surface, its grasp point on the blade.
    cloud = cloud_of([stalk(rng, 0.0, 0.012), leaf(rng, 0.0, -0.042)], [STALK_RGB, STALK_RGB])
    out = run(cloud, [(0.0, -0.042, 0.15), (0.0, 0.0, 0.15)])
    assert out.reasons[0] is not None and "leaf" in out.reasons[0]
    assert out.confidence[0] < 0.5
    assert out.reasons[1] is None


def test_the_gap_of_a_clump_is_dropped() -> None:
    rng = np.random.default_rng(2)
    r = 0.012
    # Two stalks 3 cm apart surface to surface; the grasp point in the gap between them.
    cloud = cloud_of([stalk(rng, -0.027, r), stalk(rng, 0.027, r)], [STALK_RGB, STALK_RGB])
    out = run(cloud, [(0.0, -0.005, 0.15), (-0.027, 0.0, 0.15), (0.027, 0.0, 0.15)])
    assert out.reasons[0] is not None
    assert out.reasons[1:] == [None, None]


def test_leaf_coloured_points_fail_the_colour_test_and_a_colourless_cloud_skips_it() -> None:
    rng = np.random.default_rng(3)
    cloud = cloud_of([stalk(rng, 0.0, 0.012)], [LEAF_RGB])
    out = run(cloud, [(0.0, 0.0, 0.15)])
    assert out.reasons[0] is not None and "coloured like a leaf" in out.reasons[0]
    bare = PointCloud(cloud.xyz, None, cloud.normals)
    out = run(bare, [(0.0, 0.0, 0.15)])
    assert out.reasons == [None]
    assert out.warnings and "no colour" in out.warnings[0]


def test_a_grasp_point_with_too_few_points_near_it_is_dropped_not_returned_unchecked() -> None:
    rng = np.random.default_rng(4)
    cloud = cloud_of([stalk(rng, 0.0, 0.012, n=3000)], [STALK_RGB])
    out = run(cloud, [(0.3, 0.0, 0.15)])
    assert out.reasons[0] is not None and out.reasons[0].startswith("too few points")
    assert out.confidence[0] == 0.0


def test_a_point_off_its_stalks_other_slices_is_dropped() -> None:
    rng = np.random.default_rng(5)
    cloud = cloud_of([stalk(rng, 0.0, 0.012), stalk(rng, 0.11, 0.012)], [STALK_RGB, STALK_RGB])
    pos = np.array([(0.0, 0.0, 0.05), (0.0, 0.0, 0.15), (0.11, 0.0, 0.25)])
    groups, slices = np.zeros(3, dtype=np.int64), np.arange(3)
    out = check_grasp_points(pos, groups, slices, cloud, level_basis(UP), GraspCheckParams(), VIEW)
    assert out.reasons[:2] == [None, None]
    assert out.reasons[2] is not None and "disagrees" in out.reasons[2]


def test_fit_local_needs_three_points() -> None:
    assert fit_local(np.zeros((2, 3)), np.zeros((2, 3)), None, GraspCheckParams()) is None


def test_bounds_are_validated() -> None:
    with pytest.raises(ValueError, match="radius_m"):
        GraspCheckParams(radius_m=(0.02, 0.01))
    with pytest.raises(ValueError, match="inlier_m"):
        GraspCheckParams(inlier_m=0.001, max_residual_m=0.002)


def test_pipeline_c_returns_confidences_and_the_dropped_points_with_reasons() -> None:
    rng = np.random.default_rng(6)
    # Camera frame (OpenCV: -y up): stalks 0.35 m deep, and a blade as bright standing 3 cm
    # beside the middle one (a pale leaf: no colour test tells it from a stalk).
    parts = [stalk(rng, x, 0.012, n=12000) for x in (-0.12, 0.0, 0.13)]
    parts.append(leaf(rng, 0.062, -0.012, n=8000))
    xyz = np.concatenate(parts)
    cam = np.column_stack([xyz[:, 0], -(xyz[:, 2] - 0.15), xyz[:, 1] + 0.35])
    rgb = np.tile(STALK_RGB, (len(cam), 1)).astype(np.uint8)
    params = GraspParams(
        check=GraspCheckParams(), axis_radius_m=(0.004, 0.025), brightness_factor=0.9
    )
    res = detect_grasp_points(PointCloud(cam, rgb), params, up=(0.0, -1.0, 0.0))
    assert res.grasp_points, res.reason
    assert all(g.confidence is not None and 0.5 <= g.confidence <= 1.0 for g in res.grasp_points)
    for g in res.grasp_points:  # every one on a stalk's axis, none on the blade
        x, z = g.position[0], g.position[2]
        assert min(abs(x - sx) for sx in (-0.12, 0.0, 0.13)) < 0.006 and abs(z - 0.35) < 0.006
    dropped = res.model_extra["dropped_grasp_points"]
    assert dropped and all(d["reason"] for d in dropped)
    assert {g.stalk for g in res.grasp_points} == set(range(len(res.stalks)))
    # Without the check the blade gives grasp points of its own, and none has a confidence.
    unchecked = detect_grasp_points(
        PointCloud(cam, rgb), params.model_copy(update={"check": None}), up=(0.0, -1.0, 0.0)
    )
    assert any(abs(g.position[0] - 0.062) < 0.025 for g in unchecked.grasp_points)
    assert all(g.confidence is None for g in unchecked.grasp_points)


def test_pipeline_c_on_a_colourless_cloud_warns_instead_of_failing() -> None:
    rng = np.random.default_rng(7)
    xyz = np.concatenate([stalk(rng, x, 0.012, n=12000) for x in (-0.12, 0.0, 0.13)])
    cam = np.column_stack([xyz[:, 0], -(xyz[:, 2] - 0.15), xyz[:, 1] + 0.35])
    params = GraspParams(
        check=GraspCheckParams(), axis_radius_m=(0.004, 0.025), brightness_factor=0.9
    )
    res = detect_grasp_points(PointCloud(cam), params, up=(0.0, -1.0, 0.0))
    assert res.grasp_points
    assert any("no colour" in w for w in res.model_extra["warnings"])


def test_a_thin_stalk_smeared_by_stitching_is_judged_by_the_circle_behind_its_surface() -> None:
    # A 6 mm stalk seen as two layers 3 mm apart (odometry drift between frames), 1.5 mm
    # noise: the free fit shrinks to the smallest radius with points all round it, as if a
    # side no camera sees were there; the circle behind the surface fits as well, and holds.
    rng = np.random.default_rng(2)
    radius = 0.006
    layers = [
        stalk(rng, dx, radius, 1500, y=dy, half_arc=1.2, noise_m=0.0015)
        for dx, dy in ((0.0, 0.0), (0.003, -0.003))
    ]
    cloud = cloud_of(layers, [STALK_RGB, STALK_RGB])
    params = GraspCheckParams()
    near = np.flatnonzero(np.abs(cloud.xyz[:, 2] - 0.15) <= params.half_height_m)
    near = near[:: int(np.ceil(len(near) / params.max_points))]
    assert cloud.normals is not None
    free = fit_local(cloud.xyz[near], cloud.normals[near], None, params, VIEW[None])
    assert free is not None and free.front_fraction < params.min_front_fraction
    out = run(cloud, [(0.0, -radius, 0.15)])
    assert out.reasons == [None]
    f = out.fits[0]
    assert f is not None and f.front_fraction >= params.min_front_fraction
    assert 0.005 <= f.radius_m <= 0.012


def test_local_radii_may_differ_between_slices_unless_a_ratio_is_set() -> None:
    # Noisy short arcs give one stalk's slices radii several times apart (module docstring):
    # by default only the axes must agree.
    rng = np.random.default_rng(6)
    low, high = stalk(rng, 0.0, 0.005), stalk(rng, 0.0, 0.02)
    cloud = cloud_of([low[low[:, 2] < 0.15], high[high[:, 2] >= 0.15]], [STALK_RGB, STALK_RGB])
    pos = np.array([(0.0, -0.005, 0.07), (0.0, -0.02, 0.23)])
    groups, slices = np.zeros(2, dtype=np.int64), np.arange(2)
    out = check_grasp_points(pos, groups, slices, cloud, level_basis(UP), GraspCheckParams(), VIEW)
    assert out.reasons == [None, None]
    strict = GraspCheckParams(max_radius_ratio=3.0)
    out = check_grasp_points(pos, groups, slices, cloud, level_basis(UP), strict, VIEW)
    assert all(r is not None and "radius" in r for r in out.reasons)


def test_a_curled_blade_flatter_than_any_stalk_is_dropped_a_thick_stalk_is_not() -> None:
    rng = np.random.default_rng(0)
    # A blade 3 cm wide curled to a 4 cm radius, facing the camera: the fit is held at the
    # largest stalk radius, and its normals turn through only ~35 degrees.
    blade = stalk(rng, 0.0, 0.04, y=0.04, half_arc=0.4)
    cloud = cloud_of([blade], [STALK_RGB])
    out = run(cloud, [(0.0, 0.0, 0.15)])
    assert out.reasons[0] is not None and "flatter than a stalk" in out.reasons[0]
    assert run(cloud, [(0.0, 0.0, 0.15)], min_arc_flat_rad=0.0).reasons == [None]
    thick = cloud_of([stalk(rng, 0.0, 0.02)], [STALK_RGB])
    assert run(thick, [(0.0, -0.02, 0.15)]).reasons == [None]
