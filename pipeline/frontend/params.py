"""Parameter models of the front end, apart from its steps: the stereo matchers'
(:class:`SgbmParams`, :class:`BmParams`), so that a parameter model (the twin's, pipeline C's)
can hold them without importing OpenCV, and the stitching's (:class:`StitchParams`,
:class:`IcpStage`), shared by the pair registration (:mod:`.icp`), the stitching
(:mod:`.stitch`) and the pipelines that stitch, without importing Open3D's ICP.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Rgb = tuple[int, int, int]


class SgbmParams(BaseModel):
    """OpenCV StereoSGBM settings for colour pairs (thesis 6.1.2).

    ``num_disparities`` and ``min_disparity`` are in pixels of the full-resolution input; with
    ``downsample`` f > 1 the images are shrunk f times before matching (the thesis shrank its
    9 MP images 4x) and the search range is scaled to match (rounded up to a multiple of 16).
    The default ``downsample`` is 1 because our 1 MP cameras do not need it; set 4 to reproduce
    the thesis's 9 MP setup. ``p1``/``p2`` default to OpenCV's recommended
    8*channels*block^2 and 32*channels*block^2.

    ``match_colour``: match on all three channels instead of the pair's grey (luma) images.
    Off by default: on the Aloe pair grey matching costs less time for the same quality
    (coverage, share off by more than 2 px, median error); the cloud is coloured from the
    left image either way.

    ``pad_left``: pad the pair on the left by the search range so the leftmost columns, which
    OpenCV leaves unmatched, are searched too (on the Aloe pair a large gain in coverage).
    ``lr_check``: also match right-to-left and drop left pixels whose disparity disagrees with the
    right view by more than ``lr_max_diff_px``. It is off by default: on the Aloe pair it more
    than doubles the CPU time (the two matches run side by side, on two threads) to remove
    about one point of the share of pixels off by more than 2 px, which is well inside the
    front end's 5 % without it. ``fill_max_px``: afterwards fill
    holes of at most that width along a row when both ends agree within ``fill_max_jump_px``
    (0, the default, disables). Mode 3WAY is the default: on the Aloe pair it is as accurate
    as HH and several times faster. Measured on the Aloe pair (full resolution, 1282x1110,
    against its ground truth; time on its 1.1 MP top): ``stalkbot bench frontend`` prints
    defaults, ``lr_check``, ``match_colour`` and ``downsample=2`` side by side.
    """

    model_config = ConfigDict(extra="forbid")

    min_disparity: int = Field(0, ge=-1024, le=1024)
    num_disparities: int = Field(256, ge=16, le=1024)
    block_size: int = Field(5, ge=1, le=31)
    p1: int | None = Field(None, ge=0)
    p2: int | None = Field(None, ge=0)
    disp12_max_diff: int = Field(-1, ge=-1)
    pre_filter_cap: int = Field(63, ge=1, le=63)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0)
    mode: Literal["sgbm", "hh", "3way", "hh4"] = "3way"
    match_colour: bool = False
    downsample: int = Field(1, ge=1, le=16)
    pad_left: bool = True
    lr_check: bool = False
    lr_max_diff_px: float = Field(1.0, ge=0.0)
    fill_max_px: int = Field(0, ge=0, le=256)
    fill_max_jump_px: float = Field(1.0, ge=0.0)

    @model_validator(mode="after")
    def _check(self) -> SgbmParams:
        if self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.p1 is not None and self.p2 is not None and self.p2 <= self.p1:
            raise ValueError(f"p2 must be greater than p1, got p1={self.p1} p2={self.p2}")
        return self


class BmParams(BaseModel):
    """OpenCV StereoBM settings for grey pairs (the DUO3D camera of chapter 5, 640x480).

    Search range in full-resolution pixels, as in :class:`SgbmParams`.
    """

    model_config = ConfigDict(extra="forbid")

    min_disparity: int = Field(0, ge=-1024, le=1024)
    num_disparities: int = Field(64, ge=16, le=1024)
    block_size: int = Field(15, ge=5, le=255)
    pre_filter_cap: int = Field(31, ge=1, le=63)
    texture_threshold: int = Field(10, ge=0)
    uniqueness_ratio: int = Field(15, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0)
    disp12_max_diff: int = Field(1, ge=-1)
    downsample: int = Field(1, ge=1, le=16)
    pad_left: bool = True

    @model_validator(mode="after")
    def _check(self) -> BmParams:
        if self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        return self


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
