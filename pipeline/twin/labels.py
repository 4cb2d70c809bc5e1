"""Label codes of twin pixels and points (label images and per-point label arrays, int32).

======  ==========================================
code    meaning
======  ==========================================
0       background: nothing hit, beyond range, or a stereo outlier point
1       ground (soil)
2       green leaf blade
3       dead (brown, necrotic) leaf
4       vine
1000+i  stalk with truth id ``i`` (leaf sheaths wrapping it included)
======  ==========================================
"""

import numpy as np
from numpy.typing import ArrayLike, NDArray

BACKGROUND = 0
GROUND = 1
LEAF = 2
DEAD_LEAF = 3
VINE = 4
STALK_BASE = 1000

NAMES = {
    BACKGROUND: "background",
    GROUND: "ground",
    LEAF: "leaf",
    DEAD_LEAF: "dead_leaf",
    VINE: "vine",
}


def stalk_label(stalk_id: int) -> int:
    """The label code of stalk ``stalk_id``."""
    return STALK_BASE + int(stalk_id)


def stalk_id_from_label(labels: ArrayLike) -> NDArray[np.int64]:
    """Stalk id per label (-1 where the label is not a stalk), same shape as ``labels``."""
    lab = np.asarray(labels, dtype=np.int64)
    return np.where(lab >= STALK_BASE, lab - STALK_BASE, -1)
