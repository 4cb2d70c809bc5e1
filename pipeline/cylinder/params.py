"""Parameters of pipeline A (thesis chapter 5, Table 5.1): :class:`CylinderParams`."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class CylinderParams(BaseModel):
    """Settings of pipeline A. Defaults follow thesis Table 5.1 where the table has a value.

    Table 5.1: N_iterations 10,000 (``max_iterations``); theta 0.17 rad (``max_axis_angle_rad``);
    r_tol 10 mm (``inlier_distance_m``); r_2D 5 mm (``vote_radius_m``); 30 repeats (5.2 text).
    The table's radius limits (20 and 30 mm, labels swapped) are diameters of the stalks
    tested (SPEC section 3 A), i.e. radius 10-15 mm: :meth:`thesis` keeps exactly those. The
    default range is wider, 6-18 mm: the thesis's stalks were >25 mm in diameter, but young
    stalks, tillers and corn are thinner and bases thicker (the twin's stalks span 9.6-16.5 mm
    radius, which 10-15 mm would partly reject); the angle, normal and arc tests keep leaves
    out.

    Beyond the table (all can be switched off; :meth:`thesis` does): the second point of a pair
    is drawn from the first's ``pair_cell_m`` voxel instead of anywhere; pairs whose normals
    are within ``min_pair_normal_angle_rad`` of parallel are skipped; p2 must also lie within
    ``inlier_distance_m`` of the hypothesis surface; an inlier's normal must be within
    ``inlier_normal_angle_rad`` of the surface normal (a separate angle threshold, not PCL's
    weighted mix of metres and radians); the inliers' normals must turn through at least
    ``min_arc_rad`` around the axis (a stalk seen from one side shows about 2 rad of arc, a
    flat leaf or wall none); MSAC scoring (``msac``: an inlier at distance d from the surface
    counts 1 - (d / r_tol)^2, so touching tillers do not win as one fat cylinder); early
    termination at ``probability``; the refit's soft-L1 loss
    (``refine_robust_scale_m``; None: plain squares). The refit itself is not in the thesis
    (PCL's ``setOptimizeCoefficients`` is its counterpart) but is always done.
    """

    model_config = ConfigDict(extra="forbid")

    max_iterations: int = Field(10_000, ge=1, description="pairs drawn per repeat (Table 5.1)")
    repeats: int = Field(30, ge=1, le=1000, description="RANSAC runs voted on (5.2)")
    max_axis_angle_rad: float = Field(0.17, gt=0.0, le=math.pi / 2, description="theta")
    radius_min_m: float = Field(0.006, gt=0.0)
    radius_max_m: float = Field(0.018, gt=0.0)
    inlier_distance_m: float = Field(0.010, gt=0.0, description="r_tol (Table 5.1)")
    vote_radius_m: float = Field(0.005, gt=0.0, description="r_2D (Table 5.1)")
    inlier_normal_angle_rad: float | None = Field(0.35, gt=0.0, le=math.pi / 2)
    min_pair_normal_angle_rad: float = Field(0.1, ge=0.0, lt=math.pi / 2)
    pair_cell_m: float | None = Field(0.03, gt=0.0, description="second point from this cell")
    check_second_point: bool = True
    probability: float | None = Field(0.999, gt=0.0, lt=1.0)
    min_inliers: int = Field(30, ge=3)
    msac: bool = Field(True, description="score 1 - (d/r_tol)^2 per inlier, not 1 (Alg. 1)")
    min_arc_rad: float = Field(0.5, ge=0.0, le=math.pi, description="inlier normals' spread")
    screen_points: int = Field(512, ge=16, description="random subset scoring every hypothesis")
    verify_top: int = Field(8, ge=1, description="best screened hypotheses re-scored")
    verify_points: int = Field(8192, ge=16, description="subset the best few are re-scored on")
    batch_size: int = Field(2000, ge=1, description="pairs drawn per numpy batch")
    refine_points: int = Field(600, ge=6, description="inliers used by the least squares")
    refine_robust_scale_m: float | None = Field(0.002, gt=0.0, description="soft-L1 scale")
    cluster_radius_m: float = Field(0.02, gt=0.0, description="crossings this close: one stalk")
    dark_min_rgb: tuple[int, int, int] = (15, 15, 15)
    pass_through_m: tuple[float, float] | None = Field(
        (0.05, 2.0), description="kept range along the camera z axis (None: no pass-through)"
    )
    normal_k: int = Field(20, ge=3, description="neighbours for normals (PCL peer uses 20)")

    @model_validator(mode="after")
    def _ranges(self) -> CylinderParams:
        if self.radius_min_m >= self.radius_max_m:
            raise ValueError(
                f"radius_min_m ({self.radius_min_m}) must be below radius_max_m "
                f"({self.radius_max_m})"
            )
        if self.pass_through_m is not None and self.pass_through_m[0] >= self.pass_through_m[1]:
            raise ValueError(f"pass_through_m must be (lo, hi) with lo < hi: {self.pass_through_m}")
        if any(not 0 <= c <= 255 for c in self.dark_min_rgb):
            raise ValueError(f"dark_min_rgb values must be in 0..255: {self.dark_min_rgb}")
        return self

    @classmethod
    def thesis(cls) -> CylinderParams:
        """Table 5.1 as printed (radius limits read as diameters), every extension off."""
        return cls(
            radius_min_m=0.010,
            radius_max_m=0.015,
            inlier_normal_angle_rad=None,
            min_pair_normal_angle_rad=0.0,
            pair_cell_m=None,
            check_second_point=False,
            probability=None,
            min_arc_rad=0.0,
            refine_robust_scale_m=None,
            msac=False,
        )


PARAMETER_SETS = {"default": CylinderParams, "thesis": CylinderParams.thesis}
"""Named parameter sets: the defaults and Table 5.1 as printed (:meth:`CylinderParams.thesis`)."""
