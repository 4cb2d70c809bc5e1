"""Parameters of pipeline B (thesis chapter 6, Table 6.1): :class:`StalkParams` and the models
it holds (slices, clump splitting, the cylinder check, the ground), and the named sets; and of
its continuous mode (6.2.2): the tracking's (:class:`TrackParams`) and a row map's
(:class:`RowMapParams`).

They live apart from the steps that use them so that every step module, and anything that
only needs a parameter model (the command line, the API's schemas), can import them without
importing the steps (SciPy's image functions) or each other.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline.frontend.level import LevelParams


class CircleSplitParams(BaseModel):
    """Splitting merged slice regions by normal votes for stalk axes (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    vote_radius_m: float = Field(
        default=0.013, gt=0.0, description="stalk radius the votes step back by (p - r n), m"
    )
    min_extent_m: float = Field(
        default=0.035, gt=0.0, description="try regions whose points span at least this, m"
    )
    max_extent_m: float = Field(
        default=0.12, gt=0.0, description="... and at most this (wider: leaves), m"
    )
    min_vote_spread_m: float = Field(
        default=0.007, ge=0.0, description="... whose votes spread at least this (sd), m"
    )
    min_separation_m: float = Field(
        default=0.018, gt=0.0, description="modes (axes) at least this far apart, m"
    )
    grid_m: float = Field(default=0.003, gt=0.0, description="vote histogram bin, m")
    sigma_m: float = Field(default=0.003, ge=0.0, description="vote histogram smoothing, m")
    min_share: float = Field(
        default=0.2, gt=0.0, lt=0.5, description="least share of a region's votes per part"
    )
    max_mode_spread_m: float = Field(
        default=0.015, gt=0.0, description="rms distance of a part's votes to its mode, at most"
    )
    min_points: int = Field(default=20, ge=3, description="least points voting for a part")
    max_normal_z: float = Field(
        default=0.5, ge=0.0, le=1.0, description="only points with |n_z| below this vote"
    )
    max_parts: int = Field(default=3, ge=2, le=5, description="parts a region splits into")


ThresholdMode = Literal["absolute", "density", "cloud_size"]


class SliceParams(BaseModel):
    """Slicing and histogram parameters; defaults are thesis Table 6.1 (and 7.1 for factors)."""

    model_config = ConfigDict(extra="forbid")

    n_slices: int = Field(default=6, ge=1, le=100, description="Table 6.1 N_slices")
    step_m: float = Field(default=0.1, gt=0.0, description="Table 6.1 step: slice spacing, m")
    thickness_m: float = Field(default=0.2, gt=0.0, description="layer thickness, m (6.1.3)")
    bin_m: float = Field(default=0.01, gt=0.0, le=0.5, description="histogram bin side, m")
    base_z_m: float = Field(default=0.0, description="height of the bottom of slice 0, m")
    normal_weighting: bool = Field(
        default=True, description="weight each point by 1 - |n_z| (needs normals)"
    )
    threshold_mode: ThresholdMode = "absolute"
    alpha: float = Field(default=40.0, ge=0.0, description="Table 6.1 noise threshold (counts)")
    beta: float = Field(default=80.0, ge=0.0, description="Table 6.1 seed threshold (counts)")
    alpha_strips: float = Field(default=0.3, ge=0.0, description="noise threshold, strips")
    beta_strips: float = Field(default=0.6, ge=0.0, description="seed threshold, strips")
    noise_factor: float = Field(default=200.0, gt=0.0, description="Table 7.1 noise_factor")
    hotspot_factor: float = Field(default=100.0, gt=0.0, description="Table 7.1 hotspot_factor")
    split_distance_m: float = Field(
        default=0.0, ge=0.0, description="split regions at peaks this far apart, m (0: off)"
    )
    split_sigma_m: float = Field(default=0.01, ge=0.0, description="peak smoothing, m")
    centroid: Literal["mean", "peak"] = Field(
        default="mean", description="region centre: value-weighted mean (thesis) or densest spot"
    )
    circle_split: CircleSplitParams | None = Field(
        default=None,
        description="split regions whose points' normals vote for several stalk axes "
        "(pipeline.stalks.clumps; needs normals; None: off)",
    )

    @model_validator(mode="after")
    def _ordered(self) -> SliceParams:
        if self.alpha > self.beta:
            raise ValueError(f"alpha ({self.alpha}) must not exceed beta ({self.beta})")
        if self.alpha_strips > self.beta_strips:
            raise ValueError(
                f"alpha_strips ({self.alpha_strips}) must not exceed beta_strips "
                f"({self.beta_strips})"
            )
        if self.hotspot_factor > self.noise_factor:
            raise ValueError(
                f"hotspot_factor ({self.hotspot_factor}) must not exceed noise_factor "
                f"({self.noise_factor}): the seed threshold N/hotspot must be >= the noise one"
            )
        return self

    def slice_bounds(self, index: int) -> tuple[float, float]:
        """(bottom, top) heights of slice ``index`` in metres."""
        lo = self.base_z_m + index * self.step_m
        return lo, lo + self.thickness_m


class CylinderCheckParams(BaseModel):
    """Cylinder confirmation of a stalk line (our improvement; not in the thesis).

    Radius limits follow SPEC's reading of Table 5.1 (20-30 mm diameters) widened for the
    thinner young stalks of chapter 6.
    """

    model_config = ConfigDict(extra="forbid")

    search_m: float = Field(default=0.025, gt=0.0, description="points this near the line, m")
    min_radius_m: float = Field(default=0.004, gt=0.0, description="smallest stalk radius, m")
    max_radius_m: float = Field(default=0.03, gt=0.0, description="largest stalk radius, m")
    surface_tol_m: float = Field(default=0.004, gt=0.0, description="inlier band, m")
    cos_normal: float = Field(default=0.7, ge=0.0, le=1.0, description="normal vs radial")
    min_inlier_fraction: float = Field(default=0.3, ge=0.0, le=1.0)
    min_inliers: int = Field(default=30, ge=6)
    max_shift_m: float = Field(default=0.025, gt=0.0, description="fitted axis vs line, m")
    max_tilt_rad: float = Field(default=0.25, gt=0.0, description="fitted axis vs line, rad")
    max_normal_alignment: float = Field(
        default=0.75, ge=0.0, le=1.0, description="axial resultant of inlier normals, at most"
    )
    max_points: int = Field(default=1500, ge=10, description="points used by the fit")
    short_min_inliers: int = Field(
        default=60, ge=6, description="a short stalk's least surface inliers (strong check)"
    )
    short_min_inlier_fraction: float = Field(
        default=0.5, ge=0.0, le=1.0, description="a short stalk's least inlier fraction"
    )
    short_min_radius_m: float = Field(
        default=0.009, gt=0.0, description="a short stalk's smallest fitted radius, m"
    )
    short_max_lean_rad: float = Field(
        default=0.2, gt=0.0, description="a short stalk's fitted axis from vertical, at most"
    )
    seed: int = 0

    @model_validator(mode="after")
    def _ordered(self) -> CylinderCheckParams:
        if self.min_radius_m >= self.max_radius_m:
            raise ValueError(
                f"min_radius_m ({self.min_radius_m}) must be below max_radius_m "
                f"({self.max_radius_m})"
            )
        return self


class GroundParams(BaseModel):
    """How pipeline B finds its ground (ours; the thesis only says RANSAC on brown points)."""

    model_config = ConfigDict(extra="forbid")

    level: LevelParams = Field(default_factory=LevelParams)
    max_tilt_rad: float = Field(
        default=0.6, gt=0.0, le=3.15, description="ground normal vs the given up, at most"
    )
    cell_m: float = Field(default=0.05, gt=0.0, description="cell of the lowest-points fallback, m")
    fallback_percentile: float = Field(
        default=1.0, ge=0.0, le=50.0, description="last fallback: this height is z = 0"
    )


class StalkParams(BaseModel):
    """Pipeline B parameters; defaults are thesis Table 6.1 (the published method)."""

    model_config = ConfigDict(extra="forbid")

    slices: SliceParams = Field(default_factory=SliceParams)
    base_slices: int = Field(default=2, ge=1, description="slices 0..base_slices-1 give bases")
    cone_angle_rad: float = Field(default=0.2, gt=0.0, lt=1.5, description="Table 6.1 theta")
    inlier_m: float = Field(default=0.025, gt=0.0, description="Table 6.1 rho, metres")
    min_inliers: int = Field(default=4, ge=2, description="Table 6.1 inliers_min")
    short_min_inliers: int = Field(
        default=0,
        ge=0,
        description="lines with this many inliers (below min_inliers) are stalks if their "
        "cylinder check is strong (needs cylinder; 0: off)",
    )
    normal_radius_m: float = Field(default=0.02, gt=0.0, description="normal patch radius, m")
    normal_max_nn: int = Field(default=12, ge=3, description="neighbour cap for normals")
    voxel_m: float = Field(
        default=0.0, ge=0.0, description="voxel size the cloud is thinned to first, m (0: none)"
    )
    refit_line: bool = Field(default=False, description="least-squares line through inliers")
    one_per_slice: bool = Field(default=False, description="a line takes one centroid a slice")
    best_first: bool = Field(
        default=False, description="accept the best line over all bases first (not bottom-up)"
    )
    msac: bool = Field(default=False, description="score lines by sum of 1 - (d/rho)^2")
    refit_inlier_m: float = Field(
        default=0.0, ge=0.0, description="trim the refit to centroids this near, m (0: off)"
    )
    region_height: bool = Field(default=False, description="centroid z = region points' mean")
    dedupe_m: float = Field(default=0.0, ge=0.0, description="merge axes closer than this, m")
    dedupe_fitted_m: float = Field(
        default=0.0,
        ge=0.0,
        description="after the cylinder check, merge stalks whose fitted axes are closer, m",
    )
    cylinder: CylinderCheckParams | None = Field(
        default=None, description="cylinder confirmation and sizing (None: off)"
    )
    report_axis: bool = Field(
        default=False, description="report the fitted cylinder's axis, not the centroid line"
    )
    ground: GroundParams = Field(default_factory=GroundParams)

    @staticmethod
    def thesis() -> StalkParams:
        """Table 6.1 literally: alpha = 40 and beta = 80 points, whatever the cloud's density."""
        return StalkParams()

    @staticmethod
    def published() -> StalkParams:
        """The published method with alpha and beta carried over to the cloud's size.

        As chapter 7 does (alpha = N / noise_factor, beta = N / hotspot_factor), with factors
        that give Table 6.1's 40 and 80 for a chapter-6 stitched cloud: about 500,000 points
        (chapter 7 calls its 1 M point S7 clouds "approximately twice as large"). The cloud is
        first thinned to 4 mm voxels, as the default set does (the thesis thinned its images
        4x instead); on the twin's 5-frame clouds that leaves about the thesis's 500,000.
        """
        n_thesis = 500_000
        return StalkParams(
            slices=SliceParams(
                threshold_mode="cloud_size",
                noise_factor=n_thesis / 40,
                hotspot_factor=n_thesis / 80,
            ),
            voxel_m=0.004,
        )

    @staticmethod
    def improved() -> StalkParams:
        """Our default: the published method plus the improvements in the module docstring.

        Tuned on twin flash seeds 0-19 only (held out: 100 on, which ``bench stalks`` reports),
        checked on twin variants (lower resolution, crowded and leafy, weedy and dim).
        """
        return StalkParams(
            slices=SliceParams(
                threshold_mode="density",
                alpha_strips=0.15,
                beta_strips=0.3,
                split_distance_m=0.02,
                centroid="peak",
                step_m=0.05,
                thickness_m=0.1,
                n_slices=16,
                circle_split=CircleSplitParams(),
            ),
            base_slices=8,
            min_inliers=5,
            short_min_inliers=2,
            voxel_m=0.004,
            msac=True,
            best_first=True,
            refit_line=True,
            refit_inlier_m=0.01,
            region_height=True,
            dedupe_m=0.015,
            dedupe_fitted_m=0.008,
            cylinder=CylinderCheckParams(max_points=800),
            report_axis=True,
        )


PARAMETER_SETS = {
    "thesis": StalkParams.thesis,
    "published": StalkParams.published,
    "default": StalkParams.improved,
}
"""Named parameter sets (the CLI's ``--set``)."""


DEFAULT_SET = "default"
"""The set the command line, the server and the benchmark run unless told otherwise."""


class TrackParams(BaseModel):
    """How detections from overlapping clouds are merged (ours; the thesis gives no numbers)."""

    merge_m: float = Field(default=0.03, gt=0.0, description="axis distance for one stalk, m")
    low_m: float = Field(default=0.15, description="lower reference height, m")
    high_m: float = Field(default=0.45, description="upper reference height, m")
    min_observations: int = Field(default=1, ge=1, description="detections to report a track")

    @model_validator(mode="after")
    def _ordered(self) -> TrackParams:
        if self.low_m >= self.high_m:
            raise ValueError(f"low_m ({self.low_m}) must be below high_m ({self.high_m})")
        return self


class RowMapParams(BaseModel):
    """How a row map is made: pipeline B's set, stitching and windows (those of the row
    benchmark, :class:`pipeline.stalks.bench.StalkBenchParams`), tracking, and what is reported
    (ours: a breeder's bins of a metre; a gap is at least a missing plant, twice the twin's
    widest plant spacing and more)."""

    model_config = ConfigDict(extra="forbid")

    stalk_set: str | None = Field(
        None, description="pipeline B parameter set (None: the command line's default)"
    )
    stitch: Literal["icp", "poses"] = Field(
        "icp", description="stitch each window by ICP from odometry, or place it by the poses"
    )
    window: int = Field(5, ge=1, le=50, description="frames per stitched cloud")
    stride: int = Field(2, ge=1, le=50, description="frames between stitched clouds")
    bin_m: float = Field(1.0, ge=0.05, le=1000.0, description="bin of the counts per metre, m")
    min_gap_m: float = Field(0.3, gt=0.0, le=1000.0, description="least spacing reported, m")
    row_halfwidth_m: float | None = Field(
        0.25, gt=0.0, le=10.0, description="imaged row's half-width (as the benchmark's), m"
    )
    max_dataset_gap_m: float = Field(
        1.0, ge=0.0, le=1000.0, description="most uncovered row between datasets, m"
    )
    max_path_offset_m: float = Field(
        0.3, ge=0.0, le=10.0, description="most offset across between datasets' paths, m"
    )
    track: TrackParams = Field(default_factory=TrackParams)

    @field_validator("stalk_set")
    @classmethod
    def _known_set(cls, v: str | None) -> str | None:
        if v is not None and v not in PARAMETER_SETS:
            raise ValueError(
                f"unknown parameter set {v!r}; choose from {', '.join(PARAMETER_SETS)}"
            )
        return v
