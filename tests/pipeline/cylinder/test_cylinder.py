"""Pipeline A on synthetic cylinders with known axis and radius, and on degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.cloud import PointCloud
from pipeline.cylinder.detect import cluster, detect_cylinders, vote
from pipeline.cylinder.fit import Cylinder, PairSampler, refine, two_point_hypotheses
from pipeline.cylinder.params import CylinderParams
from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken

UP_CAM = np.array([0.0, -1.0, 0.0])  # OpenCV camera frame, camera level: up is -y


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def cylinder_points(
    rng: np.random.Generator,
    n: int,
    *,
    radius: float,
    center: np.ndarray,
    axis: np.ndarray,
    length: float = 0.3,
    noise: float = 0.0,
    camera: tuple[float, float, float] | None = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Points (and true normals) on a cylinder; only the side facing ``camera`` if given."""
    a = _unit(axis)
    e1 = _unit(np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0]))
    e2 = np.cross(a, e1)
    t = rng.uniform(-length / 2, length / 2, 4 * n)
    phi = rng.uniform(0.0, 2 * math.pi, 4 * n)
    nrm = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    pts = center + t[:, None] * a + radius * nrm
    if camera is not None:
        # What one camera sees: the arc whose normals face it (less than half the cylinder).
        to_cam = _unit_rows(np.asarray(camera) - pts)
        seen = (nrm * to_cam).sum(axis=1) > 0.15
        pts, nrm = pts[seen], nrm[seen]
    pts, nrm = pts[:n], nrm[:n]
    return pts + rng.normal(0.0, noise, pts.shape), nrm


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def scene(
    rng: np.random.Generator,
    *,
    radius: float = 0.012,
    axis: tuple[float, float, float] = (0.05, -1.0, 0.04),
    center: tuple[float, float, float] = (0.03, 0.0, 0.45),
    n: int = 20_000,
    outliers: int = 5_000,
    noise: float = 0.001,
) -> PointCloud:
    pts, _ = cylinder_points(
        rng, n, radius=radius, center=np.array(center), axis=np.array(axis), noise=noise
    )
    junk = np.array(center) + rng.uniform(-0.2, 0.2, (outliers, 3))
    xyz = np.vstack([pts, junk])
    return PointCloud(xyz, np.full(xyz.shape, 128, np.uint8))


def target_axis_error(det_stalk: object, axis: np.ndarray) -> float:
    d = _unit(np.subtract(det_stalk.top, det_stalk.base))  # type: ignore[attr-defined]
    return float(np.arccos(min(1.0, abs(d @ _unit(axis)))))


def test_two_point_hypothesis_is_exact_on_a_clean_cylinder() -> None:
    rng = np.random.default_rng(0)
    axis = _unit(np.array([0.1, -1.0, 0.05]))
    center = np.array([0.02, 0.0, 0.4])
    pts, nrm = cylinder_points(rng, 200, radius=0.013, center=center, axis=axis, camera=None)
    hyp, valid = two_point_hypotheses(
        pts[:100], nrm[:100], pts[100:], nrm[100:], UP_CAM, min_normal_sin=0.1
    )
    assert valid.sum() > 50
    h = hyp.take(valid)
    assert np.allclose(h.radius, 0.013, atol=1e-9)
    assert np.allclose(np.abs(h.axis @ axis), 1.0, atol=1e-9)
    assert np.all(h.axis @ UP_CAM >= 0)  # oriented along up
    q = h.center - center
    off = q - np.outer(q @ axis, axis)
    assert np.allclose(np.linalg.norm(off, axis=1), 0.0, atol=1e-9)  # centre lies on the axis


def test_parallel_normals_are_invalid() -> None:
    p1 = np.array([[0.0, 0.0, 0.5]])
    p2 = np.array([[0.01, 0.0, 0.5]])
    n = np.array([[0.0, 0.0, -1.0]])
    _, valid = two_point_hypotheses(p1, n, p2, n, UP_CAM, min_normal_sin=1e-9)
    assert not valid.any()


def test_refine_gives_an_unbiased_radius_on_a_partial_arc() -> None:
    rng = np.random.default_rng(3)
    axis = _unit(np.array([0.0, -1.0, 0.1]))
    pts, _ = cylinder_points(
        rng, 3000, radius=0.011, center=np.array([0.0, 0.0, 0.5]), axis=axis, noise=0.001
    )
    start = Cylinder(np.array([0.003, 0.0, 0.503]), _unit(np.array([0.05, -1.0, 0.0])), 0.014)
    fit = refine(pts, start, max_points=3000, rng=rng)
    assert abs(fit.radius - 0.011) < 3e-4
    assert math.acos(min(1.0, abs(fit.axis @ axis))) < 0.01


def test_pair_sampler_draws_cell_mates() -> None:
    rng = np.random.default_rng(4)
    xyz = rng.uniform(0.0, 0.3, (50_000, 3))  # about 50 points a cell
    sampler = PairSampler(xyz, 0.03)
    i1 = rng.integers(len(xyz), size=2000)
    i2 = sampler.draw(i1, rng)
    d = np.abs(xyz[i1] - xyz[i2])
    assert d.max() <= 0.03 + 1e-12  # same cell of some grid
    assert (i1 != i2).mean() > 0.9


@pytest.mark.parametrize(
    ("radius", "axis", "noise"),
    [
        (0.012, (0.05, -1.0, 0.04), 0.001),
        (0.010, (-0.12, -1.0, 0.0), 0.0015),
        (0.015, (0.0, -1.0, -0.1), 0.0005),
    ],
)
def test_partial_arc_with_noise_and_outliers(
    radius: float, axis: tuple[float, float, float], noise: float
) -> None:
    rng = np.random.default_rng(11)
    cloud = scene(rng, radius=radius, axis=axis, noise=noise)
    det = detect_cylinders(cloud, up=UP_CAM, seed=5)
    res = det.result
    assert res.target == 0 and res.reason is None
    s = res.stalks[0]
    assert res.grasp_points[0].stalk == 0
    assert res.grasp_points[0].position == s.crossing  # type: ignore[attr-defined]
    assert target_axis_error(s, np.array(axis)) < 0.02
    assert abs(s.radius - radius) < 0.001
    assert s.score >= 20  # most of the 30 repeats agree


def test_full_cylinder_seen_all_round() -> None:
    rng = np.random.default_rng(12)
    axis = np.array([0.1, 0.05, 1.0])
    pts, _ = cylinder_points(
        rng,
        15_000,
        radius=0.0125,
        center=np.array([1.0, 2.0, 0.5]),
        axis=axis,
        noise=0.001,
        camera=None,
    )
    xyz = np.vstack([pts, rng.uniform([0.8, 1.8, 0.3], [1.2, 2.2, 0.7], (4000, 3))])
    params = CylinderParams(pass_through_m=None)  # a world-frame cloud: no camera z filter
    res = detect_cylinders(PointCloud(xyz), params=params, seed=1).result
    s = res.stalks[res.target]
    assert target_axis_error(s, axis) < 0.02
    assert abs(s.radius - 0.0125) < 0.001


def test_two_similar_stalks_are_two_clusters() -> None:
    # Two stalks of the same size: the repeats split between them, each a cluster of votes.
    rng = np.random.default_rng(13)
    a, _ = cylinder_points(
        rng,
        15_000,
        radius=0.012,
        center=np.array([0.0, 0.0, 0.4]),
        axis=np.array([0.0, -1.0, 0.0]),
        noise=0.001,
    )
    b, _ = cylinder_points(
        rng,
        15_000,
        radius=0.012,
        center=np.array([0.1, 0.0, 0.4]),
        axis=np.array([0.05, -1.0, 0.0]),
        noise=0.001,
    )
    res = detect_cylinders(PointCloud(np.vstack([a, b])), up=UP_CAM, seed=2).result
    assert len(res.stalks) == 2
    xs = sorted(s.crossing[0] for s in res.stalks)  # type: ignore[attr-defined]
    assert abs(xs[0] - 0.0) < 0.01 and abs(xs[1] - 0.1) < 0.01
    assert sum(s.repeats for s in res.stalks) == 30  # type: ignore[attr-defined]
    assert res.stalks[0].score >= res.stalks[1].score  # the target has the most votes
    # base and top are the axis clipped to the inlier extent (each stalk spans 0.3 m)
    s = res.stalks[0]
    assert 0.25 < np.linalg.norm(np.subtract(s.top, s.base)) < 0.32
    assert np.subtract(s.top, s.base) @ UP_CAM > 0


def test_seeded_runs_repeat_exactly() -> None:
    cloud = scene(np.random.default_rng(14), n=8000, outliers=2000)
    a = detect_cylinders(cloud, up=UP_CAM, seed=7).result
    b = detect_cylinders(cloud, up=UP_CAM, seed=7).result
    assert a.stalks == b.stalks
    assert set(a.timings_s) == {"filter", "normals", "ransac", "refine", "vote"}


def test_thesis_parameter_set_finds_the_stalk() -> None:
    params = CylinderParams.thesis()
    assert (params.radius_min_m, params.radius_max_m) == (0.010, 0.015)
    assert params.max_iterations == 10_000 and params.repeats == 30
    assert params.max_axis_angle_rad == 0.17 and params.inlier_distance_m == 0.010
    assert params.vote_radius_m == 0.005 and params.probability is None
    cloud = scene(np.random.default_rng(15), n=10_000, outliers=2_000)
    res = detect_cylinders(cloud, up=UP_CAM, params=params, seed=3).result
    s = res.stalks[res.target]
    assert target_axis_error(s, np.array([0.05, -1.0, 0.04])) < 0.02
    assert abs(s.radius - 0.012) < 0.001


def test_tilted_beyond_the_angle_limit_is_not_a_stalk() -> None:
    cloud = scene(np.random.default_rng(16), axis=(0.5, -1.0, 0.0), n=10_000, outliers=1000)
    res = detect_cylinders(cloud, up=UP_CAM, seed=0).result
    assert all(target_axis_error(s, np.array([0.5, -1.0, 0.0])) > 0.1 for s in res.stalks)


def test_params_validate_and_round_trip() -> None:
    p = CylinderParams(radius_min_m=0.005, pass_through_m=(0.1, 1.0))
    assert CylinderParams.model_validate_json(p.model_dump_json()) == p
    assert CylinderParams.model_validate_json(CylinderParams.thesis().model_dump_json()) == (
        CylinderParams.thesis()
    )
    with pytest.raises(ValidationError, match="radius_min_m"):
        CylinderParams(radius_min_m=0.02, radius_max_m=0.01)
    with pytest.raises(ValidationError, match="pass_through_m"):
        CylinderParams(pass_through_m=(1.0, 0.5))
    with pytest.raises(ValidationError):
        CylinderParams(bogus=1)  # type: ignore[call-arg]


def test_vote_and_cluster() -> None:
    pts = np.array([[0, 0, 0], [0.003, 0, 0], [0.001, 0.001, 0], [0.1, 0, 0], [0.102, 0, 0.0]])
    votes = vote(pts, 0.005)
    assert votes.tolist() == [2, 2, 2, 1, 1]
    labels = cluster(pts, votes, 0.02)
    assert labels.tolist() == [0, 0, 0, 1, 1]


@pytest.mark.parametrize(
    "xyz",
    [
        np.array([[0.0, 0.0, 0.5]]),  # fewer points than a hypothesis needs
        np.array([[0.0, 0.0, 0.5], [0.01, 0.0, 0.5]]),
        np.column_stack([np.zeros(200), np.linspace(-0.1, 0.1, 200), np.full(200, 0.5)]),  # line
    ],
    ids=["one-point", "two-points", "line"],
)
def test_degenerate_input_gives_no_cylinder(xyz: np.ndarray) -> None:
    res = detect_cylinders(PointCloud(xyz), up=UP_CAM, seed=0).result
    assert res.stalks == [] and res.target is None
    assert res.reason is not None and "no cylinder found" in res.reason


def test_a_plane_gives_no_cylinder() -> None:
    rng = np.random.default_rng(17)
    # A wall facing the camera at 0.5 m, 1 mm noise: every normal is about the same.
    xy = rng.uniform(-0.15, 0.15, (20_000, 2))
    xyz = np.column_stack([xy, 0.5 + rng.normal(0, 0.001, len(xy))])
    res = detect_cylinders(PointCloud(xyz), up=UP_CAM, seed=0).result
    assert res.stalks == [] and res.target is None
    assert "no cylinder found" in (res.reason or "")


def test_everything_filtered_out_gives_no_cylinder() -> None:
    xyz = np.random.default_rng(18).uniform(-0.1, 0.1, (500, 3)) + np.array([0, 0, 0.5])
    dark = PointCloud(xyz, np.zeros((500, 3), np.uint8))
    res = detect_cylinders(dark, up=UP_CAM, seed=0).result
    assert res.stalks == [] and "0 points left" in (res.reason or "")


def test_bad_up_vector_is_a_user_error() -> None:
    with pytest.raises(StalkbotError, match="up"):
        detect_cylinders(scene(np.random.default_rng(1), n=100, outliers=0), up=(0, 0, 0))


def test_progress_and_cancel() -> None:
    cloud = scene(np.random.default_rng(19), n=5000, outliers=1000)
    seen: list[float] = []
    detect_cylinders(cloud, up=UP_CAM, seed=0, progress=lambda f, _m: seen.append(f))
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        detect_cylinders(cloud, up=UP_CAM, seed=0, cancel=token)
