"""Array helpers for gridding point clouds: the per-column minimum and maximum of an (N, D)
array, and the first member of each group of equal keys.

numpy reduces ``a.min(axis=0)`` of a C-ordered (N, 3) array one row at a time, without SIMD,
several times slower on a stitched cloud than the three strided column reductions. The
results are identical (a minimum does not depend on the order it is taken in)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def column_min(a: NDArray[np.generic]) -> NDArray[np.generic]:
    """``a.min(axis=0)`` of a non-empty 2-D array, column by column."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def column_max(a: NDArray[np.generic]) -> NDArray[np.generic]:
    """``a.max(axis=0)`` of a non-empty 2-D array, column by column."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


def group_heads(keys: NDArray[np.generic], order: NDArray[np.intp]) -> NDArray[np.intp]:
    """The entries of ``order``, a sort of ``keys``, that begin a run of equal keys: one index
    per distinct key, the first of its group in ``order`` (with a stable sort, the first in
    input order)."""
    sorted_keys = keys[order]
    head = np.empty(len(order), dtype=bool)
    head[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=head[1:])
    return order[head]
