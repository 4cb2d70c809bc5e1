"""Pipeline B (thesis chapter 6, Algorithm 2, Table 6.1): stalks in a stitched cloud.

:func:`detect_stalks` in :mod:`.detect` (levelling with fallbacks in :mod:`.level`, slices and
histograms in :mod:`.slices`, shared with pipeline C, the cylinder check in :mod:`.fit`), its
parameter models and named sets (:class:`StalkParams`) in :mod:`.params`; stalks tracked along
a row and the row's stalk map in :mod:`.tracking` (6.2.2), the row map of a traversal's
datasets in :mod:`.rowmap`; the twin benchmark in :mod:`.bench`. Names are imported on first
use (:mod:`pipeline.lazy`).
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "detect": ["detect_stalks", "extract_stalks"],
        "params": ["PARAMETER_SETS", "RowMapParams", "SliceParams", "StalkParams", "TrackParams"],
        "slices": ["slice_histograms"],
        "tracking": ["StalkMap", "stalk_map", "track_stalks"],
        "rowmap": ["RowMap", "row_map"],
    },
)
