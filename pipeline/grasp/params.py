"""Parameters of pipeline C (grasp points, thesis chapter 7, Table 7.1) and the arm's reach.

:class:`GraspParams` holds every tunable number of :mod:`pipeline.grasp.detect` with Table 7.1's
values as defaults; :func:`preset` names the published set and the set tuned on the digital twin.
The reach volumes (:class:`ReachSphere`, :class:`ReachCylinder`) describe where the arm can grip, in
the cloud's frame, for the pruning step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline.errors import StalkbotError
from pipeline.frontend.params import IcpStage, StitchParams
from pipeline.results import Vec3

Rgb = tuple[int, int, int]
CloudStage = Literal["color", "normals"]
"""A stage of the pruned cloud: after the colour test, or after the normal test as well."""
Reachability = Callable[[NDArray[np.float64]], NDArray[np.bool_]]
"""Maps (N, 3) points in the cloud's frame to (N,) booleans: can the arm reach each one."""


class ReachSphere(BaseModel):
    """The arm's reach as a ball: points within ``radius_m`` of ``center_m`` (cloud frame, m)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["sphere"] = "sphere"
    center_m: Vec3
    radius_m: float = Field(gt=0.0)

    def contains(self, xyz: NDArray[np.float64], up: NDArray[np.float64]) -> NDArray[np.bool_]:
        d2 = ((xyz - np.asarray(self.center_m)) ** 2).sum(axis=1)
        return d2 <= self.radius_m**2


class ReachCylinder(BaseModel):
    """The arm's reach as an upright cylinder (a linear stage carrying a planar arm).

    The axis runs along ``up`` through ``center_m`` (cloud frame, m); heights ``z_min_m`` ..
    ``z_max_m`` are measured along ``up`` from ``center_m``.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["cylinder"] = "cylinder"
    center_m: Vec3
    radius_m: float = Field(gt=0.0)
    z_min_m: float
    z_max_m: float

    @model_validator(mode="after")
    def _ordered(self) -> ReachCylinder:
        if self.z_min_m >= self.z_max_m:
            raise ValueError(f"z_min_m ({self.z_min_m}) must be below z_max_m ({self.z_max_m})")
        return self

    def contains(self, xyz: NDArray[np.float64], up: NDArray[np.float64]) -> NDArray[np.bool_]:
        rel = xyz - np.asarray(self.center_m)
        h = rel @ up
        r2 = (rel * rel).sum(axis=1) - h * h
        return (h >= self.z_min_m) & (h <= self.z_max_m) & (r2 <= self.radius_m**2)


Reach = Annotated[ReachSphere | ReachCylinder, Field(discriminator="kind")]


class GraspCheckParams(BaseModel):
    """Bounds of the grasp-point check (:mod:`pipeline.grasp.check`). No thesis values (the
    thesis has no such check): chosen on twin s7 training seeds 1-10 of the baseline, ``leaves`` and
    ``mixed`` variants (:mod:`pipeline.twin.variants`) for precision first, coverage second,
    and checked on seeds 11-30 (the second fit behind the surface and the radius agreement
    left off were chosen on both). Tighter bounds buy little more precision there for much
    coverage."""

    model_config = ConfigDict(extra="forbid")

    search_m: float = Field(
        0.022,
        gt=0.0,
        le=0.2,
        description="neighbours this far across, m: the largest radius and a margin, so a clump "
        "neighbour 2 cm off the surface stays out of a stalk's fit",
    )
    half_height_m: float = Field(0.04, gt=0.0, le=0.5, description="and this far along up, m")
    min_points: int = Field(20, ge=5, description="points the check needs to run")
    max_points: int = Field(
        300, ge=20, description="fit at most this many of them (an even stride through them)"
    )
    radius_m: tuple[float, float] = Field(
        (0.004, 0.025),
        description="stalk radius range, m (young 5 mm to mature 17.5 mm, and noise): the fit "
        "holds the radius inside it, and a leaf or a blob then fits badly",
    )
    inlier_m: float = Field(0.005, gt=0.0, description="radial distance of a surface inlier, m")
    max_residual_m: float = Field(0.0025, gt=0.0, description="RMS radial residual, m")
    max_outside_m: float = Field(
        0.015,
        gt=0.0,
        description="how far outside the fitted stalk the grasp point may lie, m (step 4 put "
        "it on the surface or the axis; a leaf's or a gap's point lies centimetres outside)",
    )
    min_inlier_fraction: float = Field(0.3, gt=0.0, le=1.0, description="of the neighbours")
    min_arc_rad: float = Field(
        0.3, ge=0.0, le=2 * math.pi, description="spread of the inliers' normals across, rad"
    )
    min_arc_flat_rad: float = Field(
        1.0,
        ge=0.0,
        le=2 * math.pi,
        description="the spread needed when the fit is held at the largest radius, rad: points "
        "flatter than any stalk are a leaf's face unless their normals clearly turn (on the "
        "training seeds every wrong grasp point the check let through was such a fit with "
        "less than 1 rad)",
    )
    max_tilt_rad: float = Field(0.6, gt=0.0, le=math.pi / 2, description="axis to up")
    front_max_rad: float = Field(
        1.75,
        gt=0.0,
        le=math.pi,
        description="a surface point seen lies within this angle, around the axis, of the "
        "direction to a camera that saw the cloud (90 degrees and a margin for noise)",
    )
    min_front_fraction: float = Field(
        0.8, gt=0.0, le=1.0, description="of the circle's points, within front_max_rad"
    )
    max_slice_offset_m: float = Field(
        0.04, gt=0.0, description="a grasp point to its stalk's line through the others, m"
    )
    slice_lean_rad: float = Field(
        0.2,
        ge=0.0,
        lt=math.pi / 2,
        description="lean allowed between slices (Table 6.1's cone angle theta, as the grouping)",
    )
    max_radius_ratio: float | None = Field(
        None,
        ge=1.0,
        description="a grasp point's fitted radius to its stalk's in the next slice, at most; "
        "None: off, as by default (on the training seeds the local radii of one stalk varied "
        "3-6 times between slices, and this test dropped only right grasp points)",
    )
    min_red_green_ratio: float | None = Field(
        0.65, ge=0.0, le=5.0, description="the neighbours' mean red over mean green; None: off"
    )
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="keep at or above this")

    @model_validator(mode="after")
    def _ordered(self) -> GraspCheckParams:
        lo, hi = self.radius_m
        if not 0.0 < lo < hi:
            raise ValueError(f"radius_m must be (low, high) with 0 < low < high, got {lo, hi}")
        if self.inlier_m < self.max_residual_m:
            raise ValueError(
                f"inlier_m ({self.inlier_m}) must be at least max_residual_m "
                f"({self.max_residual_m})"
            )
        return self


THESIS_ICP_STAGE = IcpStage(voxel_m=0.03, max_correspondence_m=0.15, max_iterations=30)
"""The thesis's ICP (6.1.2): 3 cm voxels, 0.15 m maximum correspondence distance."""


class GraspParams(BaseModel):
    """Grasp point detection settings; defaults are thesis Table 7.1 (chapter 7).

    Table 7.1: N_slices 6, step 0.1 m, z_max 0.2 (largest |normal . up| kept), color_min
    (70, 80, 40), r_neighbor 10 mm, r_normal 10 mm, hotspot_factor 100 (beta = N / 100),
    noise_factor 200 (alpha = N / 200), N the number of points being sliced. Slice thickness
    (0.2 m) and 1 cm bins are chapter 6.1.3's, which chapter 7 reuses. The grouping of
    centroids into stalks reuses Table 6.1's cone angle theta (0.2 rad) and inlier distance rho
    (0.025 m). Stitching defaults to the thesis's single ICP stage (6.1.2: 3 cm voxels, 0.15 m
    correspondences) with the library's filters, measured kernel and keep-the-odometry test
    (:class:`~pipeline.frontend.params.StitchParams`, none of them in the thesis). The
    other fields after ``reach`` are this implementation's choices; their defaults reproduce
    the thesis's method (see :meth:`tuned` for the set measured on the twin).
    """

    model_config = ConfigDict(extra="forbid")

    n_slices: int = Field(default=6, ge=1, le=100, description="Table 7.1 N_slices")
    step_m: float = Field(default=0.1, gt=0.0, description="Table 7.1 step, m")
    thickness_m: float = Field(default=0.2, gt=0.0, description="slice thickness, m (6.1.3)")
    bin_m: float = Field(default=0.01, gt=0.0, le=0.5, description="histogram bin side (6.1.3)")
    max_normal_up: float = Field(default=0.2, ge=0.0, le=1.0, description="Table 7.1 z_max")
    color_min_rgb: Rgb = Field(default=(70, 80, 40), description="Table 7.1 color_min")
    color_max_rgb: Rgb | None = Field(
        default=None,
        description="also drop points with a channel above this (clipped highlights; not thesis)",
    )
    min_red_green_ratio: float | None = Field(
        default=None,
        ge=0.0,
        le=5.0,
        description="also drop points whose red is below this times their green (not thesis)",
    )
    neighbor_radius_m: float = Field(default=0.01, gt=0.0, description="Table 7.1 r_neighbor")
    normal_radius_m: float = Field(default=0.01, gt=0.0, description="Table 7.1 r_normal")
    normal_max_nn: int = Field(default=30, ge=3, description="neighbour cap of the normal PCA")
    hotspot_factor: float = Field(default=100.0, gt=0.0, description="Table 7.1, beta = N/this")
    noise_factor: float = Field(default=200.0, gt=0.0, description="Table 7.1, alpha = N/this")
    reach: Reach | None = Field(default=None, description="prune outside this volume")
    stitch: StitchParams = Field(
        default_factory=lambda: StitchParams(stages=[THESIS_ICP_STAGE]),
        description="ICP stitching of the frames (6.1.2 / 7.3)",
    )
    frame_max_depth_m: float | None = Field(
        default=None, gt=0.0, description="before stitching, drop points deeper than this"
    )
    icp_max_points: int | None = Field(
        default=None, ge=100, description="thin each frame's ICP copy to at most this many"
    )
    voxel_m: float | None = Field(
        default=None, gt=0.0, description="after stitching, one point per cube this size"
    )
    refine_iterations: int = Field(default=1, ge=1, le=20, description="mean-of-neighbour steps")
    min_neighbors: int = Field(default=1, ge=1, description="neighbours a centroid needs")
    group_link_m: float = Field(default=0.025, gt=0.0, description="Table 6.1 rho, m")
    group_cone_rad: float = Field(default=0.2, ge=0.0, lt=math.pi / 2, description="Table 6.1")
    group_max_gap: int = Field(default=2, ge=1, description="slices a stalk link may span")
    min_group_size: int = Field(default=1, ge=1, description="centroids a stalk needs")
    neighbors_in: CloudStage = Field(
        default="normals",
        description="cloud whose points are a centroid's neighbours: the sliced one (after "
        "normal pruning) or the one before normal pruning",
    )
    brightness_factor: float = Field(
        default=1.0,
        ge=0.0,
        le=2.0,
        description="a centroid's neighbours must be brighter than this times the mean colour",
    )
    mean_color_of: CloudStage = Field(
        default="color",
        description="cloud whose mean colour a centroid's neighbours must beat (7.3: 'the "
        "total cloud ... even after color-based pruning')",
    )

    axis_radius_m: tuple[float, float] | None = Field(
        default=None,
        description="move each grasp point from the visible surface onto the stalk's axis: "
        "the radius is fitted to the point's neighbours (p = c + r n across the stalk) and kept "
        "in these bounds, metres; None keeps the surface point (the thesis's centroid). The "
        "gripper centres on the axis, so a surface point is up to a radius off on thick stalks",
    )
    axis_default_radius_m: float = Field(
        default=0.011, gt=0.0, le=0.05, description="radius used when the fit is unreliable, m"
    )
    check: GraspCheckParams | None = Field(
        default=None,
        description="check the stalk under every grasp point before returning it "
        "(:mod:`pipeline.grasp.check`); None returns them unchecked, as the thesis does",
    )

    @field_validator("color_min_rgb", "color_max_rgb")
    @classmethod
    def _rgb_range(cls, v: Rgb | None) -> Rgb | None:
        if v is not None and any(not 0 <= c <= 255 for c in v):
            raise ValueError(f"RGB values must be in 0..255, got {v}")
        return v

    @model_validator(mode="after")
    def _thresholds_ordered(self) -> GraspParams:
        if self.color_max_rgb is not None and any(
            hi < lo for lo, hi in zip(self.color_min_rgb, self.color_max_rgb, strict=True)
        ):
            raise ValueError(
                f"color_max_rgb {self.color_max_rgb} is below color_min_rgb {self.color_min_rgb}"
            )
        if self.hotspot_factor > self.noise_factor:
            raise ValueError(
                f"hotspot_factor ({self.hotspot_factor}) must not exceed noise_factor "
                f"({self.noise_factor}): the seed threshold must be at least the noise one"
            )
        return self

    @classmethod
    def published(cls) -> GraspParams:
        """Exactly thesis Table 7.1 (the defaults)."""
        return cls()

    @classmethod
    def tuned(cls) -> GraspParams:
        """Table 7.1 with the changes measured on twin s7 scenes (tuning seeds 1-22; the
        benchmark's held-out seeds are 1000-1029).

        - Stitching: two point-to-plane stages, 1.5 cm voxels / 5 cm correspondences then
          6 mm / 2 cm, with a Tukey kernel of 2.5 measured sigmas, tighter than the library's
          4.685, keeping the odometry for a pair ICP moves more than 5 cm / 0.05 rad (a slide
          onto a neighbouring stalk; the library allows 10 cm / 0.1 rad). The thesis's 3 cm /
          0.15 m stage alone slides between neighbouring stalks (5-12 cm apart) and ended
          5-13 cm off on the twin, whose odometry is 1-4 cm off; the library's three stages
          are more accurate but slower. On five default and five real-stereo-noise twin scenes
          the tuned stages register each pair, and the fifth frame, more closely than the
          single 6 mm stage used before, in less time. Each frame's ICP copy is thinned to
          40k points (by stride) first: the 6 mm grid needs no more.
        - Before stitching, each frame loses points deeper than 0.7 m (beyond the arm's 0.62 m
          reach from a stage below the camera); after stitching the bright points are thinned
          to 3 mm voxels, which gives the thesis's ~40k points.
        - noise_factor 800 / hotspot_factor 400: at 3 mm voxels a stalk section in a 0.2 m
          slice holds well under 1 % of the cloud, so beta = N / 100 seeded few stalks.
        - brightness_factor 0.5: stalks in the shade of leaves are darker than the mean
          colour; the full test dropped more centroids on stalks than off them.
        - min_red_green_ratio 0.7: twin stalks have R/G >= 0.77, leaves mostly ~0.6; bright
          leaves near the flash passed every other test. Check on real images before relying
          on it.
        - color_max_rgb (245, 245, 245): what still got through was leaf highlights clipped
          near white (G >= 245), whose hue says nothing; 1-2 % of stalk points go with them.
        - axis_radius_m (4, 25) mm: grasp points on the stalk's axis, where the gripper centres.
        - check: every grasp point's stalk is tested with a local cylinder, its slices'
          agreement and its colour (:mod:`pipeline.grasp.check`), and dropped with the reason
          when it fails: a near-vertical leaf or a clump's gap is otherwise a grasp point.
        """
        return cls(
            stitch=StitchParams(
                stages=[
                    IcpStage(voxel_m=0.015, max_correspondence_m=0.05, max_iterations=20),
                    IcpStage(voxel_m=0.006, max_correspondence_m=0.02, max_iterations=20),
                ],
                kernel_sigmas=2.5,
                max_odometry_correction_m=0.05,
                max_odometry_correction_rad=0.05,
            ),
            frame_max_depth_m=0.7,
            icp_max_points=40_000,
            voxel_m=0.003,
            noise_factor=800.0,
            hotspot_factor=400.0,
            brightness_factor=0.5,
            min_red_green_ratio=0.7,
            color_max_rgb=(245, 245, 245),
            axis_radius_m=(0.004, 0.025),
            check=GraspCheckParams(),
        )


PARAMETER_SETS = {"thesis": GraspParams.published, "tuned": GraspParams.tuned}
"""Named parameter sets: ``thesis`` (Table 7.1) and ``tuned`` (:meth:`GraspParams.tuned`)."""
PRESETS = tuple(PARAMETER_SETS)
DEFAULT_PRESET = "tuned"
"""What the command line, the server and the benchmark run unless told otherwise."""


def preset(name: str) -> GraspParams:
    """The named parameter set (:data:`PARAMETER_SETS`)."""
    if name not in PARAMETER_SETS:
        raise StalkbotError(
            f"unknown grasp parameter preset {name!r}; use one of {', '.join(PRESETS)}"
        )
    return PARAMETER_SETS[name]()


def unit_up(up: ArrayLike) -> NDArray[np.float64]:
    """``up`` as a unit 3-vector; a user error if it is not a finite non-zero 3-vector."""
    a = np.asarray(up, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not math.isfinite(n) or n == 0.0:
        raise StalkbotError(f"the up vector must be a non-zero 3-vector, got {up!r}")
    return a / n
