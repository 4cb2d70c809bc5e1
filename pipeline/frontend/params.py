"""Parameter models of the front end shared by the stitching steps and the pipelines that
stitch (:class:`StitchParams`, :class:`IcpStage`), apart from the steps so that the pair
registration (:mod:`.icp`) and the stitching (:mod:`.stitch`) can both import them, and a
parameter model (pipeline C's) can hold them without importing Open3D's ICP.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Rgb = tuple[int, int, int]


class IcpStage(BaseModel):
    """One ICP pass: voxel size of the downsampled copies, correspondence cut-off, and the scale
    of the Tukey robust kernel (None: measured on the pair, see :class:`StitchParams`)."""

    model_config = ConfigDict(extra="forbid")

    voxel_m: float = Field(gt=0.0)
    max_correspondence_m: float = Field(gt=0.0)
    max_iterations: int = Field(30, ge=1, le=1000)
    tukey_m: float | None = Field(None, gt=0.0)


class StitchParams(BaseModel):
    """ICP stitching settings (one source of truth for the library, pipeline C and the CLI).

    Filters before matching: points with depth (camera z) outside ``min_depth_m`` ..
    ``max_depth_m`` (stereo depth error grows with depth squared: 12 mm at 1.2 m for the S7
    camera's 0.35 px; real frames carry sparse background points 1.4-2.5 m away), points with
    every channel below ``dark_min_rgb`` (thesis 6.1.2's 15; None keeps them), and then, on the
    finest stage's voxel grid, voxels holding fewer than ``min_voxel_share`` times the points
    of the voxel a typical point lies in (the median over points, so the threshold scales with
    the cloud's resolution; a cloud as sparse as one point per voxel keeps all), and
    statistical outliers among the voxel centroids (``sor_k`` neighbours, ``sor_std_ratio``:
    thesis 6.1.2's filter with :class:`~pipeline.frontend.filters.FilterParams`' values; None
    skips it). On twin mast frames with real stereo noise the voxel filter is the one that
    matters: without it pairs ended up to 30 mm off; the others each change the errors by
    tenths of a millimetre. A pair whose frames keep fewer than ``min_points`` centroids at any
    stage is not registered.

    Stages run coarse to fine. The first is the thesis's (6.1.2): 3 cm voxels, 0.15 m maximum
    correspondence distance; it takes out the odometry's centimetres. The finer ones are ours
    (the thesis reports no stitching accuracy): 1 cm, then 6 mm to reach millimetres (5 mm
    is no more accurate on the twin and slower; going from 3 cm straight to 6 mm lands a few
    millimetres off). Before each stage the point-to-plane residuals of the source's
    correspondences at the current estimate are measured; their robust sigma (1.4826 MAD)
    times ``kernel_sigmas`` (Tukey's 4.685, 95 % efficiency on Gaussian noise), at least
    ``min_kernel_m`` and at most the stage's correspondence distance, is the Tukey kernel,
    unless the stage fixes ``tukey_m``. ``normal_radius_factor`` times the voxel is the radius
    for the point-to-plane normals (at most ``normal_max_nn`` neighbours: on a voxel grid a
    dozen already fix the plane); ``relative_fitness`` and ``relative_rmse`` are Open3D's
    convergence tests.

    A pair's robust fitness is measured at the finest stage with the kernel measured at ICP's
    result, for ICP's result and for the start alike: the share of the source's centroids with
    a target centroid within the correspondence distance and a point-to-plane residual r within
    the kernel k, each weighted by ``(1 - (r / k)^2)^3`` (one minus Tukey's normalised loss),
    so that it drops when a pose shifts the overlap by a fraction of the noise, where a plain
    inlier count may not. ICP's result is kept only if its fitness beats the start's and, with
    odometry, it moved the pair at most ``max_odometry_correction_m`` /
    ``max_odometry_correction_rad`` (generous by default: 10 cm / 5.7 deg, for odometry as
    poor as the tests' 3 cm / 2 deg per pose; the twin's rough odometry is up to 2 cm /
    0.6 deg off per pair, and a slide onto a neighbouring stalk is 5-12 cm). Otherwise the
    pair keeps its start.

    Without odometry each pair starts from identity, then (unless ``translation_search_m`` is 0)
    the translation within that range that best overlaps the two frames' filtered centroids'
    ``search_voxel_m`` occupancy grids (FFT correlation) is taken as the start: leaves slide
    along themselves, so ICP alone stays in the identity's local minimum once frames are 10 cm
    apart.
    """

    model_config = ConfigDict(extra="forbid")

    min_depth_m: float = Field(0.05, ge=0.0)
    max_depth_m: float = Field(1.2, gt=0.0)
    dark_min_rgb: Rgb | None = (15, 15, 15)
    min_voxel_share: float = Field(0.3, ge=0.0, le=1.0)
    sor_k: int = Field(10, ge=1, le=1000)
    sor_std_ratio: float | None = Field(1.0, gt=0.0)
    min_points: int = Field(30, ge=3)
    stages: list[IcpStage] = Field(
        default_factory=lambda: [
            IcpStage(voxel_m=0.03, max_correspondence_m=0.15, max_iterations=15),
            IcpStage(voxel_m=0.01, max_correspondence_m=0.03, max_iterations=15),
            IcpStage(voxel_m=0.006, max_correspondence_m=0.018, max_iterations=20),
        ]
    )
    kernel_sigmas: float = Field(4.685, gt=0.0)
    min_kernel_m: float = Field(0.001, gt=0.0)
    normal_radius_factor: float = Field(2.0, gt=1.0)
    normal_max_nn: int = Field(12, ge=3, le=100)
    relative_fitness: float = Field(1e-6, gt=0.0)
    relative_rmse: float = Field(1e-6, gt=0.0)
    translation_search_m: float = Field(0.3, ge=0.0, le=5.0)
    search_voxel_m: float = Field(0.02, gt=0.0)
    max_odometry_correction_m: float = Field(0.1, gt=0.0)
    max_odometry_correction_rad: float = Field(0.1, gt=0.0)

    @field_validator("dark_min_rgb")
    @classmethod
    def _rgb_range(cls, v: Rgb | None) -> Rgb | None:
        if v is not None and any(not 0 <= c <= 255 for c in v):
            raise ValueError(f"RGB values must be in 0..255, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> StitchParams:
        if not self.stages:
            raise ValueError("stitching needs at least one ICP stage")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError(
                f"min_depth_m ({self.min_depth_m}) must be below max_depth_m ({self.max_depth_m})"
            )
        return self

    @property
    def finest(self) -> int:
        """Index of the stage with the smallest voxel (where pairs are judged)."""
        return min(range(len(self.stages)), key=lambda s: self.stages[s].voxel_m)
