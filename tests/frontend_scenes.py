"""Synthetic field scenes for the front-end tests: a bumpy brown ground, leaning green stalks
with leaves, seen by a camera moving along the row (known poses)."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.cloud import PointCloud

SOIL = np.array([120, 85, 50], dtype=np.uint8)
PLANT = np.array([60, 140, 40], dtype=np.uint8)
# Camera looking along world +y from y = 0: OpenCV x right = world +x, y down = world -z,
# z forward = world +y. Columns are the camera axes in the world.
CAMERA_IN_WORLD = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T


def scene(rng: np.random.Generator, n_ground: int = 60_000, n_stalks: int = 20) -> PointCloud:
    """World frame, z up, ground near z = 0 over x in [-1, 3], y in [0.2, 1.2]."""
    g = np.column_stack(
        [rng.uniform(-1, 3, n_ground), rng.uniform(0.2, 1.2, n_ground), np.zeros(n_ground)]
    )
    g[:, 2] = 0.02 * np.sin(g[:, 0] * 5) * np.cos(g[:, 1] * 3) + rng.normal(0, 0.003, n_ground)
    parts, colours = [g], [np.tile(SOIL, (n_ground, 1))]
    for _ in range(n_stalks):
        cx, cy, r = rng.uniform(-1, 3), rng.uniform(0.5, 0.9), rng.uniform(0.01, 0.015)
        m = 3000
        th, z = rng.uniform(0, 2 * np.pi, m), rng.uniform(0, 1.2, m)
        lean = rng.normal(0, 0.05, 2)
        parts.append(np.column_stack([cx + r * np.cos(th) + lean[0] * z,
                                      cy + r * np.sin(th) + lean[1] * z, z]))  # fmt: skip
        u, v = rng.uniform(0, 0.3, 1000), rng.uniform(-0.03, 0.03, 1000)
        z0, a = rng.uniform(0.3, 1.0), rng.uniform(0, 2 * np.pi)
        leaf_z = z0 + 0.5 * u - 0.8 * u**2
        parts.append(np.column_stack([cx + u * np.cos(a) - v * np.sin(a),
                                      cy + u * np.sin(a) + v * np.cos(a), leaf_z]))  # fmt: skip
        colours.append(np.tile(PLANT, (m + 1000, 1)))
    return PointCloud(np.concatenate(parts), np.concatenate(colours))


def frames(
    rng: np.random.Generator, world: PointCloud, n: int = 5, step_m: float = 0.1
) -> tuple[list[PointCloud], np.ndarray]:
    """``n`` camera-frame clouds (1.2 m wide windows, 80 % of the points, 2 mm noise) and their
    true T_world_camera poses."""
    clouds, poses = [], []
    for i in range(n):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix() @ CAMERA_IN_WORLD
        t[:3, 3] = [i * step_m, 0.0, 0.3]
        sel = (np.abs(world.xyz[:, 0] - i * step_m - 0.3) < 0.6) & (rng.random(len(world)) < 0.8)
        cam = world.select(sel).transformed(np.linalg.inv(t))
        clouds.append(PointCloud(cam.xyz + rng.normal(0, 0.002, cam.xyz.shape), cam.rgb))
        poses.append(t)
    return clouds, np.array(poses)


def drifted(rng: np.random.Generator, poses: np.ndarray, trans_m: float, rot_deg: float):
    """Odometry: the true poses with drift growing to ``trans_m`` / ``rot_deg`` by the last."""
    out = []
    for i, t in enumerate(poses):
        f = i / max(1, len(poses) - 1)
        d = np.eye(4)
        axis = rng.normal(size=3)
        d[:3, :3] = Rotation.from_rotvec(
            axis / np.linalg.norm(axis) * np.radians(rot_deg) * f
        ).as_matrix()
        step = rng.normal(size=3)
        d[:3, 3] = step / np.linalg.norm(step) * trans_m * f
        out.append(t @ d)
    return np.array(out)


def relative_error(ta: np.ndarray, tb: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between two transforms."""
    d = np.linalg.inv(ta) @ tb
    return float(np.linalg.norm(d[:3, 3])), float(
        np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())
    )
