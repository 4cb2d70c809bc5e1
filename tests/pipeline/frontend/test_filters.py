"""Front-end filters: each on empty and one-point clouds, and what each keeps."""

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.filters import (
    FilterParams,
    color_threshold,
    crop_cylinder,
    crop_sphere,
    pass_through,
    remove_dark,
    remove_statistical_outliers,
    voxel_downsample,
)

FILTERS = [
    ("remove_dark", lambda c: remove_dark(c)),
    ("color_threshold", lambda c: color_threshold(c, (70, 80, 40))),
    ("pass_through_axis", lambda c: pass_through(c, 2, -1.0, 1.0)),
    ("pass_through_vector", lambda c: pass_through(c, [0, 1, 1], -1.0, 1.0)),
    ("sor", lambda c: remove_statistical_outliers(c, k=8)),
    ("voxel", lambda c: voxel_downsample(c, 0.1)),
    ("sphere", lambda c: crop_sphere(c, (0, 0, 0), 1.0)),
    ("cylinder", lambda c: crop_cylinder(c, (0, 0, 0), (0, 0, 1), 1.0, -1.0, 1.0)),
]


def _cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.uniform(-0.5, 0.5, (n, 3)), rng.integers(0, 256, (n, 3), dtype=np.uint8))


@pytest.mark.parametrize(("name", "fn"), FILTERS, ids=[f[0] for f in FILTERS])
@pytest.mark.parametrize("n", [0, 1, 2])
def test_filters_on_tiny_clouds(name: str, fn, n: int) -> None:
    cloud = _cloud(n)
    out, kept = fn(cloud)
    assert kept.dtype == np.intp
    assert len(out) == len(kept) <= n
    np.testing.assert_array_equal(out.xyz, cloud.xyz[kept])
    np.testing.assert_array_equal(out.rgb, cloud.rgb[kept])


@pytest.mark.parametrize(("name", "fn"), FILTERS, ids=[f[0] for f in FILTERS])
def test_kept_indices_track_points(name: str, fn) -> None:
    cloud = _cloud(500, seed=3)
    out, kept = fn(cloud)
    assert np.all(np.diff(kept) > 0)
    np.testing.assert_array_equal(out.xyz, cloud.xyz[kept])


def test_remove_dark_needs_all_channels_below() -> None:
    rgb = np.array([[10, 10, 10], [10, 10, 20], [14, 14, 14], [15, 0, 0]], dtype=np.uint8)
    c = PointCloud(np.zeros((4, 3)), rgb)
    _, kept = remove_dark(c, (15, 15, 15))
    np.testing.assert_array_equal(kept, [1, 3])


def test_color_threshold_every_channel() -> None:
    rgb = np.array([[70, 80, 40], [69, 200, 200], [255, 255, 255], [100, 90, 39]], np.uint8)
    c = PointCloud(np.zeros((4, 3)), rgb)
    np.testing.assert_array_equal(color_threshold(c, (70, 80, 40))[1], [0, 2])
    np.testing.assert_array_equal(color_threshold(c, (70, 80, 40), (250, 250, 250))[1], [0])
    with pytest.raises(StalkbotError, match="below min_rgb"):
        color_threshold(c, (70, 80, 40), (60, 60, 60))


def test_colour_filters_refuse_uncoloured_cloud() -> None:
    with pytest.raises(StalkbotError, match="no rgb"):
        remove_dark(PointCloud(np.zeros((3, 3))))


def test_pass_through_inclusive_and_direction() -> None:
    xyz = np.array([[0, 0, 0.5], [0, 0, 1.0], [0, 0, 1.5], [1, 1, 0]], dtype=float)
    c = PointCloud(xyz)
    np.testing.assert_array_equal(pass_through(c, 2, 0.5, 1.0)[1], [0, 1])
    # Along (1, 1, 0) / sqrt 2 the last point is at sqrt 2.
    np.testing.assert_array_equal(pass_through(c, [1, 1, 0], 1.4, 1.5)[1], [3])
    with pytest.raises(StalkbotError, match="lo <= hi"):
        pass_through(c, 0, 1.0, 0.0)
    with pytest.raises(StalkbotError, match="0, 1 or 2"):
        pass_through(c, 3, 0.0, 1.0)


def test_statistical_outliers_drop_far_points() -> None:
    rng = np.random.default_rng(1)
    dense = rng.normal(0, 0.01, (2000, 3))
    far = rng.uniform(1, 2, (20, 3))
    c = PointCloud(np.vstack([dense, far]))
    _, kept = remove_statistical_outliers(c, k=10, std_ratio=1.0)
    assert not np.isin(np.arange(2000, 2020), kept).any()
    assert np.isin(np.arange(2000), kept).mean() > 0.8


def test_voxel_one_point_per_cell() -> None:
    rng = np.random.default_rng(2)
    c = PointCloud(rng.uniform(0, 1, (5000, 3)))
    out, _ = voxel_downsample(c, 0.25)
    cells = np.floor(out.xyz / 0.25).astype(int)
    assert len(np.unique(cells, axis=0)) == len(out) == 64
    with pytest.raises(StalkbotError, match="positive"):
        voxel_downsample(c, 0.0)


@pytest.mark.parametrize(("voxel_m", "far"), [(0.003, False), (0.003, True), (1e-7, True)])
def test_voxel_keeps_the_first_point_of_each_cube_in_input_order(voxel_m: float, far: bool) -> None:
    """Against np.unique's first occurrences, at sizes whose keys fit 32 bits, fit 64 (points
    2 km apart), and need the unique-rows fallback (1e-7 m cubes over 2 km)."""
    rng = np.random.default_rng(7)
    xyz = np.concatenate([rng.uniform(-1, 1, (20_000, 3)), rng.uniform(-1, 1, (5000, 3)).round(2)])
    if far:
        xyz[:10] = [1000.0, -1000.0, 3.0]
    cells = np.floor(xyz / voxel_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    out, kept = voxel_downsample(PointCloud(xyz), voxel_m)
    np.testing.assert_array_equal(kept, np.sort(first))
    np.testing.assert_array_equal(out.xyz, xyz[kept])


def test_crops() -> None:
    xyz = np.array([[0, 0, 0], [0.9, 0, 0], [1.1, 0, 0], [0, 0, 2.0], [0.5, 0.5, 1.5]])
    c = PointCloud(xyz)
    np.testing.assert_array_equal(crop_sphere(c, (0, 0, 0), 1.0)[1], [0, 1])
    np.testing.assert_array_equal(crop_cylinder(c, (0, 0, 0), (0, 0, 2), 1.0, 0, 1.8)[1], [0, 1, 4])
    with pytest.raises(StalkbotError, match="non-zero"):
        crop_cylinder(c, (0, 0, 0), (0, 0, 0), 1.0, 0, 1)


def test_params_round_trip_and_validate() -> None:
    p = FilterParams()
    assert FilterParams.model_validate_json(p.model_dump_json()) == p
    assert p.dark_min_rgb == (15, 15, 15) and p.color_min_rgb == (70, 80, 40)
    with pytest.raises(ValueError):
        FilterParams(dark_min_rgb=(300, 0, 0))


def test_statistical_outliers_match_a_brute_force_reference() -> None:
    rng = np.random.default_rng(4)
    centre = np.array([500.0, -200.0, 3.0])
    surface = rng.normal(0, 0.02, (3000, 3)) * [1, 1, 0.1] + centre
    noise = rng.uniform(-0.1, 0.1, (150, 3)) + centre
    xyz = np.vstack([surface, noise, surface[:5]])  # five duplicated points
    d = np.linalg.norm(xyz[:, None, :] - xyz[None, :, :], axis=2)
    d.sort(axis=1)
    mean = d[:, 1:11].mean(axis=1)
    expect = np.flatnonzero((mean > 0) & (mean <= mean.mean() + 1.5 * mean.std(ddof=1)))
    _, kept = remove_statistical_outliers(PointCloud(xyz), k=10, std_ratio=1.5)
    np.testing.assert_array_equal(kept, expect)
    assert kept.dtype == np.intp
    pairs = np.vstack([rng.normal(0, 0.01, (200, 3))] * 2)  # every point has a twin
    np.testing.assert_array_equal(remove_statistical_outliers(PointCloud(pairs), k=1)[1], [])
