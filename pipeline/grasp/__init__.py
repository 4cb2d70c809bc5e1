"""Pipeline C (thesis chapter 7, Table 7.1): grasp points in a stitched mast-camera cloud.

:func:`detect_grasp_points` and :func:`detect_grasp_points_in_frames` in :mod:`.detect`, each
step on its own in :mod:`.steps`, :class:`GraspParams` and the reach volumes in :mod:`.params`,
the twin benchmark in :mod:`.bench`. Names are imported on first use (:mod:`pipeline.lazy`).
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "detect": [
            "detect_grasp_points",
            "detect_grasp_points_in_frames",
            "prune_frame",
            "stitch_frames",
            "up_from_pose",
        ],
        "params": [
            "PARAMETER_SETS",
            "PRESETS",
            "GraspParams",
            "ReachCylinder",
            "ReachSphere",
            "Reachability",
            "preset",
        ],
        "steps": [
            "group_into_stalks",
            "level_basis",
            "mean_brightness",
            "order_for_planner",
            "prune",
            "refine_centroids",
            "slice_centroids",
        ],
    },
)
