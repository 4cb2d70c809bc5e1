"""Twin geometry and rendering against analytic truth: one known vertical stalk on flat ground."""

import numpy as np
import pytest

from pipeline.twin import labels
from pipeline.twin.cameras import PROFILES, q_matrix, shrink_intrinsics
from pipeline.twin.field import generate_field, mesh_field
from pipeline.twin.mesh import Material
from pipeline.twin.noise import depth_sigma_m, noisy_cloud
from pipeline.twin.params import (
    FieldParams,
    MotionParams,
    NoiseParams,
    OdometryParams,
    RenderParams,
)
from pipeline.twin.poses import odometry, rotation_camera_in_robot, trajectory
from pipeline.twin.render import Scene, render_view, sensor, sensor_noise
from pipeline.twin.specs import FieldGeometry, Ground, StalkSpec

STALK_XY = (0.02, 0.40)
RADIUS = 0.015
CAM_Z = 0.3


def one_stalk_field() -> FieldGeometry:
    stalk = StalkSpec(
        id=7,
        plant=0,
        row=0,
        base=np.array([*STALK_XY, 0.0]),
        axis=np.array([0.0, 0.0, 1.0]),
        height_m=1.0,
        radius_base_m=RADIUS,
        taper=1.0,
        nodes_m=np.array([]),
        rind_strength_n=76.0,
        tint=np.array([0.6, 0.7, 0.4]),
    )
    return FieldGeometry([stalk], [], [], Ground(), (-0.5, 0.5), (-0.3, 1.5))


@pytest.fixture(scope="module")
def view() -> tuple[np.ndarray, object]:
    mesh = mesh_field(one_stalk_field(), FieldParams(node_bulge=0.0, stalk_sides=64), 1.2)
    pose = np.eye(4)
    pose[:3, :3] = rotation_camera_in_robot(0.0)
    pose[:3, 3] = (0.0, 0.0, CAM_Z)
    K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
    v = render_view(Scene(mesh), K, 320, 240, pose, pose[:3, 3], 0.4, 3.0, RenderParams())
    return K, v


def analytic_depth(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """z-depth where the pixel rays hit the vertical cylinder (NaN: miss). Camera at
    (0, 0, CAM_Z) looking along +y, image x = world x, image y = world -z."""
    dx = (u - K[0, 2]) / K[0, 0]  # world x per unit depth (depth runs along world y)
    a = dx**2 + 1.0
    b = -2.0 * (dx * STALK_XY[0] + STALK_XY[1])
    c = STALK_XY[0] ** 2 + STALK_XY[1] ** 2 - RADIUS**2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, (-b - np.sqrt(disc)) / (2 * a), np.nan)


def test_stalk_depth_matches_ray_cylinder_distance_within_1mm(view: tuple) -> None:
    K, v = view
    vv, uu = np.nonzero(v.labels == labels.stalk_label(7))
    assert len(uu) > 500
    expected = analytic_depth(K, uu.astype(float), vv.astype(float))
    assert np.isfinite(expected).all()
    err = np.abs(v.depth[vv, uu] - expected)
    assert err.max() < 1e-3
    assert np.median(err) < 2e-4


def test_labels_match_geometry(view: tuple) -> None:
    K, v = view
    h, w = v.labels.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    z = analytic_depth(K, uu, vv)
    height = CAM_Z - (vv - K[1, 2]) / K[1, 1] * np.nan_to_num(z, nan=1.0)
    stalk = v.labels == labels.stalk_label(7)
    inside = np.isfinite(z) & (height > 0.01)
    # Away from the silhouette (half a pixel of facet error), labels agree exactly.
    z_left = analytic_depth(K, uu - 1.0, vv)
    z_right = analytic_depth(K, uu + 1.0, vv)
    clear = np.isfinite(z_left) == np.isfinite(z_right)
    assert (stalk[clear] == inside[clear]).all()
    # Below the horizon everything else is flat ground at the analytic distance.
    ground = v.labels == labels.GROUND
    vv_g, uu_g = np.nonzero(ground)
    zg = CAM_Z / ((vv_g - K[1, 2]) / K[1, 1])
    assert np.abs(v.depth[vv_g, uu_g] - zg).max() < 1e-3 * np.maximum(zg, 1.0).max()
    assert (v.labels[: int(K[1, 2]) - 2][~stalk[: int(K[1, 2]) - 2]] == labels.BACKGROUND).all()


def test_shading_stalk_brighter_than_background_and_colour_rule(view: tuple) -> None:
    _, v = view
    h, w = v.labels.shape
    noise = sensor_noise(h, w, RenderParams(), np.random.default_rng(0), grayscale=False)
    img = sensor(v.rgb, RenderParams(), noise, grayscale=False)
    stalk = v.labels == labels.stalk_label(7)
    centre = stalk & (np.abs(np.arange(v.labels.shape[1]) - np.median(np.nonzero(stalk)[1])) < 5)
    rgb = img[centre].astype(int)
    keep = (rgb >= (70, 80, 40)).all(axis=1)
    assert keep.mean() > 0.8, "chapter-7 colour rule should keep the lit face of a stalk"
    assert img[v.labels == labels.BACKGROUND].mean() < 15


def test_noise_grows_with_depth_squared() -> None:
    prof = PROFILES["flash"]
    K, w, h = prof.intrinsics(0.25)
    K = shrink_intrinsics(K, 1)
    depth = np.full((h, w), 0.5, np.float32)
    depth[:, w // 2 :] = 1.0
    lab = np.full((h, w), labels.GROUND, np.int32)
    colour = np.zeros((h, w, 3), np.uint8)
    params = NoiseParams(sigma_disparity_px=0.5, outlier_fraction=0.0)
    cloud, _ = noisy_cloud(
        depth, lab, colour, K, prof.baseline_m, (0.05, 3.0), params, np.random.default_rng(1)
    )
    near = cloud.xyz[cloud.xyz[:, 2] < 0.75, 2]
    far = cloud.xyz[cloud.xyz[:, 2] >= 0.75, 2]
    s_near, s_far = near.std(), far.std()
    f = K[0, 0]
    assert s_near == pytest.approx(depth_sigma_m(0.5, f, prof.baseline_m, 0.5), rel=0.05)
    assert s_far / s_near == pytest.approx(4.0, rel=0.1)


def test_outliers_are_labelled_background() -> None:
    K = np.array([[300.0, 0, 49.5], [0, 300.0, 49.5], [0, 0, 1]])
    depth = np.full((100, 100), 0.5, np.float32)
    lab = np.full((100, 100), labels.stalk_label(1), np.int32)
    cloud, out_lab = noisy_cloud(
        depth,
        lab,
        np.zeros((100, 100), np.uint8),
        K,
        0.1,
        (0.05, 3.0),
        NoiseParams(outlier_fraction=0.1),
        np.random.default_rng(2),
    )
    bg = out_lab == labels.BACKGROUND
    assert 0.05 < bg.mean() < 0.15
    assert np.abs(cloud.xyz[~bg, 2] - 0.5).max() < 0.01
    assert cloud.rgb is not None and cloud.rgb.shape == (len(cloud), 3)


def test_odometry_drifts_but_stays_within_a_few_cm() -> None:
    prof = PROFILES["flash"]
    for seed in range(5):
        rng = np.random.default_rng(seed)
        poses, planar = trajectory(prof, 5, 1.0, Ground(), MotionParams(), rng)
        odo = odometry(prof, planar, float(poses[0][2, 3]), OdometryParams(), rng)
        err = [np.linalg.norm(p[:3, 3] - o[:3, 3]) for p, o in zip(poses, odo, strict=True)]
        assert max(err) < 0.03
        steps = np.linalg.norm(np.diff([p[:3, 3] for p in poses], axis=0), axis=1)
        assert np.allclose(steps, 0.1, atol=0.01)
    drift = [np.linalg.norm(p[:3, 3] - o[:3, 3]) for p, o in zip(poses, odo, strict=True)]
    assert drift[-1] > 1e-4  # it does drift


def test_q_matrix_reprojects_depth() -> None:
    K = np.array([[1000.0, 0, 400], [0, 1000.0, 300], [0, 0, 1]])
    Q = q_matrix(K, 0.12)
    hom = Q @ np.array([500.0, 300.0, 240.0, 1.0])
    xyz = hom[:3] / hom[3]
    assert xyz[2] == pytest.approx(1000 * 0.12 / 240)
    assert xyz[0] == pytest.approx(100 / 1000 * xyz[2])


def test_field_has_what_the_issue_asks_for() -> None:
    params = FieldParams(vine_probability=0.3, sheath_probability=1.0)
    f = generate_field(params, np.random.default_rng(4), (0.0, 4.0), 0.5, 1.5)
    stalks = f.stalks
    rows = {s.row: s.base[1] for s in stalks}
    assert set(rows) == {0, 1}
    ys0 = np.array([s.base[1] for s in stalks if s.row == 0])
    ys1 = np.array([s.base[1] for s in stalks if s.row == 1])
    assert np.median(ys1) - np.median(ys0) == pytest.approx(0.76, abs=0.02)
    plants = np.bincount([s.plant for s in stalks])
    assert plants.max() in (2, 3) and (plants >= 2).any()  # tillers
    row0 = sorted({s.plant: s.base[0] for s in stalks if s.row == 0}.values())
    assert 0.05 <= np.median(np.diff(row0)) <= 0.12
    lean = np.array([np.arccos(s.axis[2]) for s in stalks])
    assert lean.max() <= 0.17 + 1e-9 and lean.max() > 0.05
    diam = np.array([2 * s.radius_base_m for s in stalks])
    assert diam.min() >= 0.020 and diam.max() <= 0.035
    gaps = np.concatenate([np.diff(s.nodes_m) for s in stalks])
    assert gaps.min() >= 0.10 and gaps.max() <= 0.20
    dead = [leaf for leaf in f.leaves if leaf.label == labels.DEAD_LEAF]
    assert dead and max(leaf.centers[0, 2] for leaf in dead) < 0.3
    steep = [
        leaf
        for leaf in f.leaves
        if leaf.centers[0, 2] < 0.15 and leaf.centers[-1, 2] - leaf.centers[0, 2] > 0.25
    ]
    assert steep  # near-vertical leaves close to the ground (thesis Figure 6.7)
    assert f.vines and f.sheaths
    mesh = mesh_field(f, params, 1.5)
    sheath = (mesh.materials == Material.LEAF) & (mesh.labels >= labels.STALK_BASE)
    assert sheath.any()  # sheaths are coloured as leaves, labelled as their stalk
    assert {labels.GROUND, labels.LEAF, labels.DEAD_LEAF, labels.VINE} <= set(mesh.labels.tolist())
