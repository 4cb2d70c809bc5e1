"""Pipeline B's benchmark helpers (pipeline.stalks.bench) that need no twin dataset."""

import numpy as np

from pipeline.cloud import PointCloud
from pipeline.stalks.bench import thinned


def test_thinned_is_a_seeded_uniform_subset() -> None:
    rng = np.random.default_rng(0)
    cloud = PointCloud(rng.uniform(0, 1, (10_000, 3)), rng.integers(0, 255, (10_000, 3), np.uint8))
    a, b = thinned(cloud, 2_500, seed=3), thinned(cloud, 2_500, seed=3)
    assert len(a) == 2_500 and np.array_equal(a.xyz, b.xyz) and a.rgb is not None
    # Every kept point is one of the cloud's, none twice, order kept.
    rows = {tuple(p): i for i, p in enumerate(cloud.xyz)}
    kept = np.array([rows[tuple(p)] for p in a.xyz])
    assert len(np.unique(kept)) == 2_500 and (np.diff(kept) > 0).all()
    assert not np.array_equal(a.xyz, thinned(cloud, 2_500, seed=4).xyz)
    # Uniform: each half of the unit cube keeps about half of the points.
    assert abs((a.xyz[:, 0] < 0.5).mean() - 0.5) < 0.05
    assert thinned(cloud, 20_000) is cloud and thinned(cloud, None) is cloud
