"""The twin's parameter models, apart from the modules that use them: the field's
(:class:`FieldParams`), the renderer's (:class:`RenderParams`), the stereo noise model's
(:class:`NoiseParams`), the path's and the odometry's (:class:`MotionParams`,
:class:`OdometryParams`), the per-seed variation (:class:`VariationParams`) and all of a
generation's (:class:`TwinParams`).

Here so that the field and the parts of a plant it draws (:mod:`.organs`, :mod:`.hard_cases`)
can all read the field's settings, the named variants (:mod:`.variants`) can build a generation's
settings, and a command line or a request model can hold them, without importing the renderer
(Open3D, OpenCV) or one another.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.frontend.params import BmParams, SgbmParams

Stage = Literal["young", "mature"]

# Stalk diameters (m) by growth stage, from issue 2: young 10-25 mm, mature energy sorghum 20-35 mm.
STAGE_DIAMETER_M: dict[str, tuple[float, float]] = {
    "young": (0.010, 0.025),
    "mature": (0.020, 0.035),
}


HARD_CASES = ("standing_leaf_probability", "clump_probability", "hidden_stalk_probability")
"""The probabilities of the hard cases (issue 16); all 0: the field from before them."""


class FieldParams(BaseModel):
    """Everything that shapes the field. Defaults: issue 2 and thesis 3.1 / 5.3 / 6.1.

    Rows 0.76 m apart, a plant every 5-12 cm, stalk lean up to 0.17 rad (the cylinder
    pipeline's vertical limit, Table 5.1), nodes every 10-20 cm (issue 2). Rind strength
    (76 N mean, 10 N sd) and the leaf, vine and ground shapes have no thesis values; they are
    chosen to resemble the thesis's field images (Figure 6.7: a near-vertical leaf) and so
    that about 70 % of the brown points a flash frame sees are ground, the rest dead leaves
    (6.1.2).

    The hard cases' defaults are the default mix (the variant ``mixed`` of
    :mod:`pipeline.twin.variants`) at rates chosen to be realistic, not measured (the thesis
    has no values): a standing leaf beside 15 % of the plants, a tight clump for a third of
    them (issue 16's rate), and 5 % of the row-0 stalks hidden but for a window (the blades
    hiding one span about 0.26 m of the row and half-hide its neighbours, so about 12 % of the
    row loses most of its points); half the standing leaves are as pale as a stalk. With the three
    probabilities at 0 (variant ``baseline``) the field is the one grown before they existed.
    """

    model_config = ConfigDict(extra="forbid")

    stage: Stage = "mature"
    row_spacing_m: float = Field(0.76, gt=0.2, le=2.0)
    far_row: bool = True
    plant_spacing_min_m: float = Field(0.05, gt=0.0)
    plant_spacing_max_m: float = Field(0.12, gt=0.0)
    lateral_scatter_m: float = Field(0.02, ge=0.0, le=0.2, description="sd across the row")
    diameter_min_m: float | None = Field(None, gt=0.0, description="None: by stage")
    diameter_max_m: float | None = Field(None, gt=0.0, description="None: by stage")
    taper: float = Field(0.75, gt=0.1, le=1.0, description="top radius / base radius")
    lean_max_rad: float = Field(0.17, ge=0.0, le=0.6)
    tiller_probability: float = Field(0.25, ge=0.0, le=1.0)
    tiller_spread_m: float = Field(0.015, ge=0.0, le=0.1)
    node_spacing_min_m: float = Field(0.10, gt=0.0)
    node_spacing_max_m: float = Field(0.20, gt=0.0)
    first_node_m: float = Field(0.06, ge=0.0)
    node_bulge: float = Field(0.06, ge=0.0, le=0.5, description="radius swelling at a node")
    leaf_probability: float = Field(0.55, ge=0.0, le=1.0, description="per node")
    leaf_length_min_m: float = Field(0.35, gt=0.0)
    leaf_length_max_m: float = Field(0.80, gt=0.0)
    leaf_width_min_m: float = Field(0.04, gt=0.0)
    leaf_width_max_m: float = Field(0.08, gt=0.0)
    leaf_droop_min_rad_per_m: float = Field(1.5, ge=0.0)
    leaf_droop_max_rad_per_m: float = Field(4.5, ge=0.0)
    leaf_twist_max_rad: float = Field(1.5, ge=0.0)
    leaf_elevation_min_rad: float = Field(0.5, ge=-1.5, le=1.57, description="at the node")
    leaf_elevation_max_rad: float = Field(1.15, ge=-1.5, le=1.57)
    vertical_leaf_elevation_min_rad: float = Field(1.35, ge=0.0, le=1.57)
    vertical_leaf_elevation_max_rad: float = Field(1.52, ge=0.0, le=1.57)
    vertical_leaf_probability: float = Field(0.12, ge=0.0, le=1.0, description="per plant")
    dead_leaf_max_height_m: float = Field(0.25, ge=0.0)
    dead_leaf_probability: float = Field(0.35, ge=0.0, le=1.0, description="per low node")
    dead_leaf_size: float = Field(
        0.5, gt=0.0, le=2.0, description="length and width of a dead leaf / a green one's"
    )
    sheath_probability: float = Field(0.3, ge=0.0, le=1.0, description="per green leaf")
    weeds_per_m2: float = Field(
        0.0, ge=0.0, le=500.0, description="grass blades on the soil (e.g. 15 for a weedy plot)"
    )
    vine_probability: float = Field(0.05, ge=0.0, le=1.0, description="per stalk")
    vine_height_min_m: float = Field(0.4, gt=0.0)
    vine_height_max_m: float = Field(1.0, gt=0.0)
    ground_roughness_m: float = Field(0.015, ge=0.0, le=0.2)
    ground_tilt_max_rad: float = Field(0.04, ge=0.0, le=0.3)
    ridge_height_m: float = Field(0.02, ge=0.0, le=0.2)
    robot_clearance_m: float = Field(
        0.2,
        ge=0.0,
        le=1.0,
        description="no leaf reaches into this band beside the cameras' line of travel "
        "(the robot's side brushes them away)",
    )
    standing_leaf_probability: float = Field(
        0.15,
        ge=0.0,
        le=1.0,
        description="per plant: a blade standing near-vertical beside one of its stalks, at a "
        "height from the ground up to the top of the view",
    )
    standing_leaf_gap_min_m: float = Field(
        0.02, ge=0.0, le=0.3, description="from the stalk's surface to the blade's foot"
    )
    standing_leaf_gap_max_m: float = Field(0.05, ge=0.0, le=0.3)
    standing_leaf_tilt_max_rad: float = Field(
        0.3, ge=0.02, le=1.0, description="from vertical, where the standing blade starts"
    )
    standing_leaf_pale_fraction: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="of the standing blades, those pale as a stalk (drying, or bleached by the "
        "flash): the ones a colour test cannot tell from a stalk",
    )
    clump_probability: float = Field(
        1.0 / 3.0,
        ge=0.0,
        le=1.0,
        description="per plant: 2-3 near-parallel stalks on one root area instead (no tillers)",
    )
    clump_gap_min_m: float = Field(
        0.02, ge=0.0, le=0.3, description="clear gap between neighbouring clump stalks' surfaces"
    )
    clump_gap_max_m: float = Field(0.04, ge=0.0, le=0.3)
    clump_splay_max_rad: float = Field(
        0.01, ge=0.0, le=0.2, description="each clump stalk's tilt from the clump's common lean"
    )
    hidden_stalk_probability: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="per row-0 stalk: leaves across it hide it from the cameras but for a window",
    )
    hidden_window_min_m: float = Field(
        0.10, gt=0.0, le=1.0, description="height of a hidden stalk's open window"
    )
    hidden_window_max_m: float = Field(0.25, gt=0.0, le=1.0)
    rind_strength_mean_n: float = Field(76.0, gt=0.0)
    rind_strength_sd_n: float = Field(10.0, ge=0.0)
    stalk_sides: int = Field(24, ge=6, le=256, description="tessellation around a stalk")

    @model_validator(mode="after")
    def _ranges(self) -> FieldParams:
        for lo, hi in (
            ("plant_spacing_min_m", "plant_spacing_max_m"),
            ("diameter_min_m", "diameter_max_m"),
            ("node_spacing_min_m", "node_spacing_max_m"),
            ("leaf_length_min_m", "leaf_length_max_m"),
            ("leaf_width_min_m", "leaf_width_max_m"),
            ("leaf_droop_min_rad_per_m", "leaf_droop_max_rad_per_m"),
            ("leaf_elevation_min_rad", "leaf_elevation_max_rad"),
            ("vertical_leaf_elevation_min_rad", "vertical_leaf_elevation_max_rad"),
            ("vine_height_min_m", "vine_height_max_m"),
            ("standing_leaf_gap_min_m", "standing_leaf_gap_max_m"),
            ("clump_gap_min_m", "clump_gap_max_m"),
            ("hidden_window_min_m", "hidden_window_max_m"),
        ):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and a > b:
                raise ValueError(f"{lo} ({a}) must not exceed {hi} ({b})")
        return self

    def diameter_range_m(self) -> tuple[float, float]:
        lo, hi = STAGE_DIAMETER_M[self.stage]
        return (self.diameter_min_m or lo, self.diameter_max_m or hi)


class RenderParams(BaseModel):
    """Lighting and sensor settings (no thesis values; chosen so that, at the camera's nominal
    distance, stalks pass the chapter-7 colour rule RGB >= (70, 80, 40) and most leaves fail)."""

    model_config = ConfigDict(extra="forbid")

    flash_gain: float = Field(
        1.0,
        gt=0.0,
        description="brightness of a facing white surface "
        "at the nominal distance, as a fraction of full scale",
    )
    ambient: float = Field(0.04, ge=0.0, le=1.0)
    sky: float = Field(
        0.25,
        ge=0.0,
        le=1.0,
        description="daylight on an upward-facing surface; half of it "
        "on a vertical one, none on a downward-facing one",
    )
    background: float = Field(0.015, ge=0.0, le=1.0, description="grey level of empty sky")
    flash_beam_power: float = Field(
        2.0, ge=0.0, le=8.0, description="flash brightness falls as cos^p of the off-axis angle"
    )
    noise_sd: float = Field(1.5, ge=0.0, description="sensor noise, 8-bit levels")
    knee: float = Field(0.8, gt=0.0, lt=1.0, description="highlights roll off above this level")
    blur_sigma_px: float = Field(0.5, ge=0.0, le=5.0)


class NoiseParams(BaseModel):
    """Disparity noise and outliers of the truth-depth clouds (sub-pixel SGBM is good to a few
    tenths of a pixel on textured surfaces).

    ``mismatch_fraction`` of the pixels (not already outliers) get their depth multiplied by
    ``1 + e``, ``e`` uniform in ``mismatch_depth_error``. ``background_fraction`` of the pixels
    where the truth has no surface get a point at a depth uniform in ``background_depth_m``,
    coloured as the (unlit, dark) image there; these are added after the range cut, since they
    stand for what a matcher with a deeper search range finds beyond the rendered range.
    """

    model_config = ConfigDict(extra="forbid")

    sigma_disparity_px: float = Field(0.3, ge=0.0, le=5.0)
    outlier_fraction: float = Field(0.005, ge=0.0, le=0.5)
    mismatch_fraction: float = Field(0.0, ge=0.0, le=0.5)
    mismatch_depth_error: tuple[float, float] = (-0.40, 0.50)
    background_fraction: float = Field(0.0, ge=0.0, le=1.0)
    background_depth_m: tuple[float, float] = (1.4, 2.5)

    @model_validator(mode="after")
    def _ranges(self) -> NoiseParams:
        lo, hi = self.mismatch_depth_error
        if not -1.0 < lo <= hi:
            raise ValueError(f"mismatch_depth_error must have -1 < low <= high, got {lo}, {hi}")
        near, far = self.background_depth_m
        if not 0.0 < near <= far:
            raise ValueError(f"background_depth_m must have 0 < near <= far, got {near}, {far}")
        return self

    @classmethod
    def real_stereo(cls) -> NoiseParams:
        """What real mast-camera stereo frames carry (measured on five of them): 0.35 px of
        disparity noise, 2 % of pixels mismatched by -40 % to +50 % of their depth, and sparse
        dark background points 1.4-2.5 m away (a fifth of the pixels without a surface)."""
        return cls(
            sigma_disparity_px=0.35,
            mismatch_fraction=0.02,
            mismatch_depth_error=(-0.40, 0.50),
            background_fraction=0.2,
            background_depth_m=(1.4, 2.5),
        )


class MotionParams(BaseModel):
    """How the true path departs from a straight line (no thesis values)."""

    model_config = ConfigDict(extra="forbid")

    heading_wander_rad: float = Field(0.01, ge=0.0, le=0.3)
    shake_rad: float = Field(0.004, ge=0.0, le=0.1)
    shake_m: float = Field(0.002, ge=0.0, le=0.05)


class OdometryParams(BaseModel):
    """Wheel-odometry error model: scale error and heading drift accumulate with distance."""

    model_config = ConfigDict(extra="forbid")

    scale_error_sd: float = Field(0.01, ge=0.0, le=0.2, description="fraction of distance")
    step_noise_sd: float = Field(0.005, ge=0.0, le=0.2, description="fraction of each step")
    yaw_drift_sd_rad_per_m: float = Field(0.01, ge=0.0, le=0.5)
    yaw_noise_sd_rad_per_sqrt_m: float = Field(0.002, ge=0.0, le=0.5)
    tilt_drift_sd_rad_per_m: float = Field(
        0.0, ge=0.0, le=0.5, description="roll and pitch drift rates, drawn per run"
    )

    @classmethod
    def rough(cls) -> OdometryParams:
        """Odometry on rough ground: 5 % scale error, 0.03 rad/m heading and 0.02 rad/m tilt
        drift. Over five frames (0.4 m) the fifth pose relative to the first is off by a median
        12 mm / 0.95 deg against the true (shaken) poses, 30 mm / 1.5 deg at the 90th
        percentile (200 runs)."""
        return cls(
            scale_error_sd=0.05,
            step_noise_sd=0.01,
            yaw_drift_sd_rad_per_m=0.03,
            yaw_noise_sd_rad_per_sqrt_m=0.004,
            tilt_drift_sd_rad_per_m=0.02,
        )


class VariationParams(BaseModel):
    """Per-seed randomisation of density, lean, occlusion and lighting, so pipelines are tuned
    for fields in general, not one field. Each pair is a (low, high) uniform range; with
    ``enabled`` false the parameters are used as given."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    density: tuple[float, float] = (0.8, 1.25)
    lean_max_rad: tuple[float, float] = (0.08, 0.17)
    leaf_probability: tuple[float, float] = (0.35, 0.75)
    tiller_probability: tuple[float, float] = (0.1, 0.4)
    vine_probability: tuple[float, float] = (0.0, 0.1)
    flash_gain: tuple[float, float] = (0.8, 1.25)
    ambient: tuple[float, float] = (0.02, 0.08)
    sky: tuple[float, float] = (0.1, 0.4)

    @model_validator(mode="after")
    def _ordered(self) -> VariationParams:
        for name in type(self).model_fields:
            v = getattr(self, name)
            if isinstance(v, tuple) and v[0] > v[1]:
                raise ValueError(f"{name}: low {v[0]} exceeds high {v[1]}")
        return self


class TwinParams(BaseModel):
    """Every setting of a twin generation; the manifest records the one actually used."""

    model_config = ConfigDict(extra="forbid")

    field: FieldParams = Field(default_factory=FieldParams)
    render: RenderParams = Field(default_factory=RenderParams)
    noise: NoiseParams = Field(default_factory=NoiseParams)
    motion: MotionParams = Field(default_factory=MotionParams)
    odometry: OdometryParams = Field(default_factory=OdometryParams)
    variation: VariationParams = Field(default_factory=VariationParams)
    sgbm: SgbmParams | None = Field(None, description="None: derived from the profile")
    bm: BmParams | None = Field(None, description="None: derived from the profile")
