"""A synthetic row for the row map's tests (library, command line, API): stalks standing in a
row along +x at y = 0.5 m over brown ground, seen by a camera driving along +x and looking at
+y, written as a dataset (no images, no truth) in a fraction of a second, so pipeline B's
continuous mode runs on it in a few seconds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cloud import PointCloud, write_cloud
from pipeline.twin.dataset import FrameModel, Manifest

ROW_Y_M = 0.5
VIEW_HALF_M = 0.35
CAMERA_Z_M = 0.3
# OpenCV camera axes in the world: x right = +x, y down = -z, z forward = +y.
R_WORLD_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def row_stalks(length_m: float, spacing_m: float, gap: tuple[float, float] | None) -> list[float]:
    """Stalk positions along x every ``spacing_m``, none inside ``gap``."""
    xs = np.arange(0.05, length_m, spacing_m)
    if gap is not None:
        xs = xs[(xs < gap[0]) | (xs > gap[1])]
    return [float(x) for x in xs]


def _world(stalk_xs: Sequence[float], lo: float, hi: float, rng: np.random.Generator) -> Any:
    """World points in ``[lo, hi]`` along x: brown ground and the camera-facing halves of 1 cm
    stalks 0.8 m tall, green."""
    parts, colours = [], []
    for x in stalk_xs:
        if not lo - 0.02 <= x <= hi + 0.02:
            continue
        t, z = rng.uniform(-np.pi, 0.0, 2500), rng.uniform(0.0, 0.8, 2500)
        parts.append(np.column_stack([x + 0.01 * np.cos(t), ROW_Y_M + 0.01 * np.sin(t), z]))
        colours.append(np.tile((60, 160, 60), (2500, 1)))
    n = int(60_000 * (hi - lo))
    g = rng.uniform((lo, 0.2, -0.002), (hi, 0.9, 0.002), (n, 3))
    parts.append(g)
    colours.append(np.tile((120, 90, 50), (n, 1)))
    return np.concatenate(parts), np.concatenate(colours).astype(np.uint8)


def write_row_dataset(
    root: Path,
    frame_xs: Sequence[float],
    stalk_xs: Sequence[float],
    *,
    seed: int = 0,
    lateral_m: float = 0.0,
    generator: dict[str, Any] | None = None,
) -> Path:
    """A dataset in ``root``: one frame at each x of ``frame_xs`` (camera at ``lateral_m``
    across), its cloud what the camera sees of the row, in the camera frame."""
    rng = np.random.default_rng(seed)
    (root / "frames").mkdir(parents=True)
    frames = []
    for i, x in enumerate(frame_xs):
        xyz, rgb = _world(stalk_xs, x - VIEW_HALF_M, x + VIEW_HALF_M, rng)
        xyz = xyz + np.array([0.0, lateral_m, 0.0])
        pose = np.eye(4)
        pose[:3, :3] = R_WORLD_CAMERA
        pose[:3, 3] = (x, lateral_m, CAMERA_Z_M)
        cam = (xyz - pose[:3, 3]) @ R_WORLD_CAMERA  # R^T (p - t), row-wise
        rel = f"frames/{i:04d}_cloud.ply"
        write_cloud(PointCloud(cam, rgb), root / rel)
        frames.append(FrameModel(index=i, cloud=rel, pose=pose.tolist(), odometry=pose.tolist()))
    manifest = Manifest(
        profile="recorded", frames=frames, generator=generator or {"name": "rowmap test"}
    )
    (root / "manifest.json").write_text(manifest.model_dump_json(indent=1))
    return root
