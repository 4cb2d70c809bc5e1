"""The per-column minimum and maximum agree with numpy's axis-0 reductions."""

import numpy as np
import pytest

from pipeline.arrays import column_max, column_min, group_heads


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64, np.int32])
@pytest.mark.parametrize("shape", [(1, 3), (1000, 2), (5000, 3)])
def test_columns_match_axis_zero(dtype: type, shape: tuple[int, int]) -> None:
    a = (np.random.default_rng(3).normal(0, 100, shape)).astype(dtype)
    b = a[::2]  # a strided view too
    for x in (a, b):
        for ours, theirs in ((column_min(x), x.min(axis=0)), (column_max(x), x.max(axis=0))):
            assert ours.dtype == theirs.dtype
            np.testing.assert_array_equal(ours, theirs)


def test_nan_propagates_like_numpy() -> None:
    a = np.array([[0.0, 1.0], [np.nan, 2.0]])
    np.testing.assert_array_equal(column_min(a), a.min(axis=0))


def test_group_heads_give_the_first_of_each_key_in_a_stable_sort() -> None:
    keys = np.random.default_rng(5).integers(0, 50, 2000)
    _, first = np.unique(keys, return_index=True)
    np.testing.assert_array_equal(group_heads(keys, np.argsort(keys, kind="stable")), first)
    assert len(group_heads(keys[:0], np.arange(0))) == 0
