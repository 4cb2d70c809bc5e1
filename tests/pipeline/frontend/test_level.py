"""Ground levelling: tilted clouds come out with the ground flat at z = 0 and +z up."""

import numpy as np
import pytest
from frontend_scenes import SOIL, scene
from scipy.spatial.transform import Rotation

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.level import (
    LevelParams,
    brown_mask,
    level_ground,
    rotation_between,
    surface_tilt_rad,
)


def _tilt_deg(ground: np.ndarray) -> float:
    normal = np.linalg.svd(ground - ground.mean(axis=0), full_matrices=False)[2][2]
    return float(np.degrees(np.arccos(abs(normal[2]))))


@pytest.fixture(scope="module")
def world() -> PointCloud:
    return scene(np.random.default_rng(3))


@pytest.mark.parametrize("tilt_deg", [0.0, 7.0, 20.0])
@pytest.mark.parametrize("use_colour", [True, False])
def test_tilted_cloud_is_levelled(world: PointCloud, tilt_deg: float, use_colour: bool) -> None:
    ground = (world.rgb == SOIL).all(axis=1)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [tilt_deg, -tilt_deg / 2, 40], degrees=True).as_matrix()
    t[:3, 3] = [0.2, -0.1, 0.4]
    camera = t[:3, :3] @ [0.5, 0.0, 0.3] + t[:3, 3]  # the camera is above the ground
    cloud = world.transformed(t) if use_colour else PointCloud(world.transformed(t).xyz)
    # A world-frame cloud: no camera-frame up hint; the camera position says which side is up.
    res = level_ground(cloud, LevelParams(up_hint=None), viewpoint=camera)
    assert res.used_brown is use_colour
    out = res.cloud.xyz
    assert _tilt_deg(out[ground]) < 0.5
    assert abs(float(np.median(out[ground, 2]))) < 0.01
    assert np.median(out[~ground, 2]) > 0.3  # plants stand up: +z is up
    np.testing.assert_allclose(cloud.transformed(res.transform_array()).xyz, out)


def test_camera_frame_cloud_gets_up_away_from_ground() -> None:
    rng = np.random.default_rng(5)
    # Camera frame (y down): ground 0.3 m below the camera, plants above it.
    ground = np.column_stack(
        [rng.uniform(-1, 1, 5000), np.full(5000, 0.3), rng.uniform(0.5, 2, 5000)]
    )
    plants = np.column_stack(
        [rng.uniform(-1, 1, 2000), rng.uniform(-0.5, 0.3, 2000), rng.uniform(0.5, 2, 2000)]
    )
    res = level_ground(PointCloud(np.vstack([ground, plants])))
    np.testing.assert_allclose(res.cloud.xyz[:5000, 2], 0.0, atol=1e-3)
    assert (res.cloud.xyz[5000:, 2] >= -1e-3).all()
    t = res.transform_array()
    assert t[2, 3] == pytest.approx(0.3, abs=1e-3)  # the camera ends up 0.3 m above the ground


def test_no_plane_is_refused() -> None:
    rng = np.random.default_rng(1)
    ball = rng.normal(size=(3000, 3))
    ball /= np.linalg.norm(ball, axis=1, keepdims=True)
    with pytest.raises(StalkbotError, match="no ground plane"):
        level_ground(PointCloud(ball), LevelParams(up_hint=None, min_inlier_fraction=0.1))
    wall = np.column_stack([rng.uniform(-1, 1, 3000), rng.uniform(-1, 1, 3000), np.ones(3000)])
    with pytest.raises(StalkbotError, match="within 34 deg of the up"):
        level_ground(PointCloud(wall))  # a plane facing the camera is not ground
    with pytest.raises(StalkbotError, match="only 2 points"):
        level_ground(PointCloud(np.zeros((2, 3))))


def test_brown_mask() -> None:
    rgb = np.array([[120, 85, 50], [60, 140, 40], [200, 200, 200], [0, 0, 0], [90, 60, 30]])
    np.testing.assert_array_equal(brown_mask(rgb.astype(np.uint8), LevelParams()),
                                  [True, False, False, False, True])  # fmt: skip


def test_rotation_between_handles_opposite_vectors() -> None:
    for a in ([0, 0, 1], [0, 0, -1], [0, -1, 0], [0.3, 0.4, 0.5]):
        r = rotation_between(a, [0, 0, 1])
        np.testing.assert_allclose(r @ (np.array(a) / np.linalg.norm(a)), [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_params_round_trip() -> None:
    p = LevelParams()
    assert LevelParams.model_validate_json(p.model_dump_json()) == p
    with pytest.raises(ValueError):
        LevelParams(hue_min_deg=60, hue_max_deg=50)


def test_surface_tilt_weights_area_not_points() -> None:
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 1, (4000, 2))
    flat = np.column_stack([xy, np.zeros(len(xy))])
    # A small patch sloping 10 degrees, sampled 20 times as densely (near the camera).
    pxy = rng.uniform(0, 0.2, (16000, 2))
    patch = np.column_stack([pxy, np.tan(np.radians(10)) * (pxy[:, 0] - 0.1)])
    pts = np.vstack([flat, patch])
    plain = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][2]
    assert np.degrees(np.arccos(abs(plain[2]))) > 0.8
    assert np.degrees(surface_tilt_rad(pts)) < 0.2
    tilted = pts @ Rotation.from_euler("x", 7, degrees=True).as_matrix().T
    assert np.degrees(surface_tilt_rad(tilted)) == pytest.approx(7.0, abs=0.5)
    with pytest.raises(StalkbotError, match="at least 3 points"):
        surface_tilt_rad(np.zeros((2, 3)))
