"""Pipeline A (thesis chapter 5): stalks as cylinders in an arm-camera cloud, by two-point
RANSAC repeated with a vote on the manipulation plane.

:func:`detect_cylinders` in :mod:`.detect`, :class:`CylinderParams` (Table 5.1) in
:mod:`.params`; the batched cylinder geometry and least-squares refit in :mod:`.fit`; the twin
benchmark (and the PCL peer) in :mod:`.bench`. Names are imported on first use
(:mod:`pipeline.lazy`).
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "detect": ["CylinderDetection", "detect_cylinders"],
        "params": ["CylinderParams"],
        "fit": ["Cylinder", "refine"],
    },
)
