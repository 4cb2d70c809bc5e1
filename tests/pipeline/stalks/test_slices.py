"""Slicing, normal-weighted histograms and region growing (pipeline.stalks.slices)."""

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import ndimage

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.stalks.params import SliceParams
from pipeline.stalks.slices import peak_centres, region_centroids, slice_histograms


def cylinder(x: float, y: float, r: float, h: float, n: int, rng: np.random.Generator):
    """Points and outward normals on a vertical cylinder surface from z = 0 to h."""
    t = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, h, n)
    nrm = np.column_stack([np.cos(t), np.sin(t), np.zeros(n)])
    return np.column_stack([x + r * nrm[:, 0], y + r * nrm[:, 1], z]), nrm


def test_region_growing_keeps_only_seeded_components() -> None:
    h = np.zeros((10, 10))
    h[1:3, 1:3] = 50.0  # above alpha, no seed: dropped
    h[6:8, 6:8] = 50.0
    h[7, 7] = 100.0  # seed
    h[5, 5] = 45.0  # diagonal neighbour of the seeded block: joins it (8-connected)
    r = region_centroids(h, alpha=40.0, beta=80.0)
    assert r.centroids_ij.shape == (1, 2)
    assert r.n_bins[0] == 5
    assert r.labels[1, 1] == 0 and r.labels[5, 5] == 1
    expected = (np.argwhere(r.labels == 1) * h[r.labels == 1][:, None]).sum(0) / r.weight[0]
    np.testing.assert_allclose(r.centroids_ij[0], expected)


def test_region_stats_and_peaks_match_whole_grid_references() -> None:
    """Region weights and centroids summed over every bin, and each region's densest bin by
    ndimage.maximum_position (no ties in random data), on many regions of a random grid."""
    rng = np.random.default_rng(4)
    h = np.pad(rng.gamma(0.3, 30.0, (120, 90)), 1)  # no region on the edge
    r = region_centroids(h, alpha=20.0, beta=60.0)
    k = len(r.weight)
    assert k > 20
    ids = np.arange(1, k + 1)
    np.testing.assert_allclose(r.weight, ndimage.sum(h, r.labels, ids), rtol=1e-12)
    np.testing.assert_allclose(r.centroids_ij, ndimage.center_of_mass(h, r.labels, ids), rtol=1e-12)
    sm = ndimage.gaussian_filter(h, 1.0)
    pos = np.array(ndimage.maximum_position(sm, r.labels, ids))
    want = []
    for region, (i, j) in zip(ids, pos, strict=True):  # the 3 x 3 mean about it, in its region
        box = np.s_[i - 1 : i + 2, j - 1 : j + 2]
        w = h[box] * (r.labels[box] == region)
        ii, jj = np.mgrid[box]
        want.append([(w * ii).sum() / w.sum(), (w * jj).sum() / w.sum()])
    np.testing.assert_allclose(peak_centres(h, r, 1.0).centroids_ij, want, rtol=1e-12)
    lone = region_centroids(np.pad(np.full((1, 1), 100.0), 2), 20.0, 60.0)
    np.testing.assert_allclose(peak_centres(np.pad(np.full((1, 1), 100.0), 2), lone, 1.0)
                               .centroids_ij, [[2.0, 2.0]])  # fmt: skip


def test_region_growing_empty_histogram() -> None:
    r = region_centroids(np.zeros((4, 4)), 0.0, 0.0)
    assert r.centroids_ij.shape == (0, 2) and not r.labels.any()


def test_cylinders_give_one_centroid_per_slice() -> None:
    rng = np.random.default_rng(0)
    pts, nrm = zip(*(cylinder(x, 0.3, 0.01, 0.7, 20000, rng) for x in (0.2, 0.6)), strict=True)
    cloud = PointCloud(np.concatenate(pts), normals=np.concatenate(nrm))
    res = slice_histograms(cloud)  # thesis thresholds: ~500 points per stalk bin
    assert [s.index for s in res] == list(range(6))
    for s in res:
        assert s.n_regions == 2
        c = s.centroids[np.argsort(s.centroids[:, 0])]
        np.testing.assert_allclose(c[:, :2], [[0.2, 0.3], [0.6, 0.3]], atol=0.006)
        np.testing.assert_allclose(c[:, 2], s.z_m)
        assert s.z_max_m - s.z_min_m == pytest.approx(0.2)
        # Every point of a region lies in the layer and in a bin of that region.
        assert (s.point_region > 0).any()
        zin = cloud.xyz[s.point_index, 2]
        assert zin.min() >= s.z_min_m and zin.max() < s.z_max_m


def test_horizontal_normals_weigh_more_than_vertical() -> None:
    rng = np.random.default_rng(1)
    xyz = np.column_stack(
        [rng.uniform(0, 0.01, 200), rng.uniform(0, 0.01, 200), np.full(200, 0.05)]
    )
    flat = PointCloud(xyz, normals=np.tile([0.0, 0.0, 1.0], (200, 1)))
    wall = PointCloud(xyz, normals=np.tile([1.0, 0.0, 0.0], (200, 1)))
    assert slice_histograms(flat)[0].n_regions == 0  # a horizontal surface weighs nothing
    assert slice_histograms(wall)[0].histogram.sum() == pytest.approx(200.0)


def test_empty_slices_and_no_normals() -> None:
    xyz = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 3.0]])  # all above the six layers
    res = slice_histograms(PointCloud(xyz), SliceParams(normal_weighting=False))
    assert len(res) == 6 and all(s.n_regions == 0 and len(s.point_index) == 0 for s in res)
    with pytest.raises(StalkbotError, match="normals"):
        slice_histograms(PointCloud(xyz))


def test_density_thresholds_carry_over_density() -> None:
    rng = np.random.default_rng(2)
    counts = []
    for n in (4000, 40000):
        p, nrm = cylinder(0.0, 0.0, 0.01, 0.7, n, rng)
        noise = rng.uniform([-0.5, -0.5, 0], [0.5, 0.5, 0.7], (n // 2, 3))
        cloud = PointCloud(np.concatenate([p, noise]), normals=np.concatenate([nrm, nrm[: n // 2]]))
        res = slice_histograms(cloud, SliceParams(threshold_mode="density"))
        counts.append([s.n_regions for s in res])
    assert counts[0] == counts[1] == [1] * 6


def test_params_validation_and_json_round_trip() -> None:
    with pytest.raises(ValidationError):
        SliceParams(alpha=90, beta=80)
    with pytest.raises(ValidationError):
        SliceParams(alpha_strips=5, beta_strips=2)
    p = SliceParams(threshold_mode="cloud_size", bin_m=0.02)
    assert SliceParams.model_validate_json(p.model_dump_json()) == p
