"""Per-point normals: orientation towards the viewpoint, and tiny clouds."""

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.frontend.normals import estimate_normals


def _cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.uniform(-0.5, 0.5, (n, 3)), rng.integers(0, 256, (n, 3), dtype=np.uint8))


def test_normals_plane_oriented_to_viewpoint() -> None:
    rng = np.random.default_rng(4)
    xyz = np.column_stack([rng.uniform(-0.1, 0.1, (3000, 2)), np.full(3000, 1.0)])
    n = estimate_normals(PointCloud(xyz)).normals
    assert n is not None
    np.testing.assert_allclose(n[:, 2], -1.0, atol=1e-6)  # towards the camera at the origin
    n2 = estimate_normals(PointCloud(xyz), k=10, viewpoint=(0, 0, 5)).normals
    np.testing.assert_allclose(n2[:, 2], 1.0, atol=1e-6)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_normals_tiny_clouds_are_unit(n: int) -> None:
    out = estimate_normals(_cloud(n))
    assert out.normals is not None and out.normals.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1.0)
