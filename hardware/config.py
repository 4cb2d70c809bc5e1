"""Configuration of the arm, stage, end effector, controllers and safety limits.

Every number the hardware layer uses lives here, in pydantic models whose defaults are the
thesis's values (chapter 4, Tables 4.2, 4.4 and 4.5, Appendices A and D) or, where the thesis
gives none (link lengths, masses, gains), a stated assumption that meets its requirements. All
models round-trip through JSON. Units are SI and in the field names.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

RPM = 2.0 * math.pi / 60.0


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MotorSpec(_Model):
    """A HEBI X5 module (Table 4.4): continuous torque and no-load speed of Appendix A's linear
    model tau = tau_m - (tau_m / w_m) w, and the peak torque of HEBI's X-Series datasheet
    (X5-1 2.5 N m, X5-4 7 N m, X5-9 13 N m; docs.hebi.us, X-Series actuators). Motion is
    planned and supervised within the continuous torque; the peak is what the drive can put
    out for a short time, i.e. when it brakes to a stop on an e-stop or M-stop."""

    name: str
    continuous_torque_nm: float = Field(gt=0.0)
    peak_torque_nm: float = Field(gt=0.0)
    no_load_speed_rad_s: float = Field(gt=0.0)
    mass_kg: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> MotorSpec:
        if self.peak_torque_nm < self.continuous_torque_nm:
            raise ValueError("peak_torque_nm must be >= continuous_torque_nm")
        return self


X5_MOTORS: dict[str, MotorSpec] = {
    "X5-1": MotorSpec(
        name="X5-1",
        continuous_torque_nm=1.3,
        peak_torque_nm=2.5,
        no_load_speed_rad_s=90 * RPM,
        mass_kg=0.315,
    ),
    "X5-4": MotorSpec(
        name="X5-4",
        continuous_torque_nm=4.0,
        peak_torque_nm=7.0,
        no_load_speed_rad_s=32 * RPM,
        mass_kg=0.335,
    ),
    "X5-9": MotorSpec(
        name="X5-9",
        continuous_torque_nm=9.0,
        peak_torque_nm=13.0,
        no_load_speed_rad_s=14 * RPM,
        mass_kg=0.36,
    ),
}
"""Table 4.4, HEBI rows (rpm converted to rad/s); peak torques from HEBI's datasheet."""

MotorName = Literal["X5-1", "X5-4", "X5-9"]


class ArmParams(_Model):
    """The planar RR arm on the stage (section 4.2, Appendix A).

    Angles: theta1 about +z from the robot's +x axis, theta2 of link 2 relative to link 1 (0 =
    straight). Link lengths are assumptions meeting Table 4.2 (reach > 0.5 m without full
    extension); Appendix A selected the X5-4 for both joints. Home trails link 1 behind the
    stage (theta1 = pi), clear of both rows. Masses: 0.15 kg aluminium tubes, the elbow's
    X5-4 (0.335 kg, Table 4.4) at link 1's tip and a 0.6 kg end effector at link 2's (Table
    4.5: under 2 kg; Figure 4.8's parts: EC16 motor and GP16S ball screw, acetal blocks,
    v-block, fingers, needle, load cell, amplifier and the DUO3D camera weigh about that).
    """

    link1_length_m: float = Field(default=0.35, gt=0.0)
    link2_length_m: float = Field(default=0.30, gt=0.0, description="elbow to v-block centre")
    link1_mass_kg: float = Field(default=0.15, ge=0.0)
    link2_mass_kg: float = Field(default=0.15, ge=0.0)
    end_effector_mass_kg: float = Field(default=0.6, ge=0.0)
    motors: tuple[MotorName, MotorName] = ("X5-4", "X5-4")
    theta1_min_rad: float = 0.05
    theta1_max_rad: float = 2.0 * math.pi - 0.05
    theta2_min_rad: float = -2.7
    theta2_max_rad: float = 2.7
    velocity_limit_rad_s: tuple[float, float] = (2.0, 2.5)
    accel_limit_rad_s2: tuple[float, float] = (6.0, 12.0)
    extension_margin_m: float = Field(
        default=0.03, ge=0.0, description="targets must lie this far inside full extension"
    )
    home_rad: tuple[float, float] = (math.pi, 0.0)

    @model_validator(mode="after")
    def _check(self) -> ArmParams:
        if not self.theta1_min_rad < self.theta1_max_rad:
            raise ValueError("theta1_min_rad must be < theta1_max_rad")
        if not self.theta2_min_rad < self.theta2_max_rad:
            raise ValueError("theta2_min_rad must be < theta2_max_rad")
        if self.link1_length_m + self.link2_length_m - self.extension_margin_m <= 0.5:
            raise ValueError("the arm must reach more than 0.5 m inside its extension margin")
        if min(self.velocity_limit_rad_s) <= 0 or min(self.accel_limit_rad_s2) <= 0:
            raise ValueError("velocity and acceleration limits must be positive")
        for i, name in enumerate(self.motors):
            if self.velocity_limit_rad_s[i] > X5_MOTORS[name].no_load_speed_rad_s:
                raise ValueError(f"joint {i + 1} velocity limit exceeds the {name} no-load speed")
        return self

    @property
    def max_reach_m(self) -> float:
        return self.link1_length_m + self.link2_length_m - self.extension_margin_m

    @property
    def min_reach_m(self) -> float:
        """Closest reachable radius given the elbow limit."""
        l1, l2 = self.link1_length_m, self.link2_length_m
        t2 = min(abs(self.theta2_min_rad), abs(self.theta2_max_rad))
        return math.sqrt(l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * math.cos(t2))


class StageParams(_Model):
    """Thomson Movopart M75 vertical stage (Appendix D: 1.6 m/s, 8 m/s^2, +-0.05 mm; Table 4.2:
    1.5 m into the canopy). The tool's height is the carriage position plus ``tool_offset_m``."""

    min_z_m: float = 0.10
    max_z_m: float = 1.50
    max_speed_m_s: float = Field(default=1.6, gt=0.0)
    max_accel_m_s2: float = Field(default=8.0, gt=0.0)
    repeatability_m: float = Field(default=5e-5, ge=0.0)
    moving_mass_kg: float = Field(default=3.5, gt=0.0, description="carriage 1.7 kg + arm")
    tool_offset_m: float = 0.0
    home_z_m: float = 0.60

    @model_validator(mode="after")
    def _check(self) -> StageParams:
        if not self.min_z_m < self.max_z_m:
            raise ValueError("stage min_z_m must be < max_z_m")
        if not self.min_z_m <= self.home_z_m <= self.max_z_m:
            raise ValueError("stage home_z_m must lie within the stroke")
        return self


class TrajectoryParams(_Model):
    """Figure 4.4's routine: hold, stage to height, align link 2 with the target, straight line
    in and out, home. Limits are fractions of the hardware limits to keep headroom.

    The alignment rotation overlaps the stage move where that is safe: the arm may turn while
    the stage travels as long as every point of it (elbow, tool, plus the gripper's half
    width) stays inside the robot's own corridor, ``corridor_half_width_m`` either side of the
    stage (section 3.1: a 0.56 m wide base with 0.10 m to the rows either side, so nothing
    grows there); it leaves the corridor, towards the row, only once the stage is within
    ``overlap_height_tolerance_m`` of the target height, i.e. among the leaves the camera saw.

    ``estop_stop_s`` caps the joints' planned speeds so that a drive braking at its peak
    torque stops its joint's worst-case inertia within that time (the e-stop target is 100
    ms; the rest is left for the velocity loop's final approach and one control period)."""

    hold_s: float = Field(default=0.2, ge=0.0, description="(a) hold while imaging")
    corridor_half_width_m: float = Field(default=0.28, gt=0.0)
    gripper_half_width_m: float = Field(default=0.04, ge=0.0)
    overlap_height_tolerance_m: float = Field(default=0.02, ge=0.0)
    estop_stop_s: float = Field(default=0.08, gt=0.0)
    approach_distance_m: float = Field(default=0.10, gt=0.0, description="length of line (c)")
    line_speed_m_s: float = Field(default=0.5, gt=0.0)
    line_accel_m_s2: float = Field(default=3.0, gt=0.0)
    limit_fraction: float = Field(default=0.9, gt=0.0, le=1.0)
    settle_tolerance_rad: float = Field(default=0.01, gt=0.0)
    settle_tolerance_m: float = Field(default=0.002, gt=0.0)
    settle_speed_rad_s: float = Field(default=0.02, gt=0.0, description="m/s for the stage")
    settle_timeout_s: float = Field(default=1.0, gt=0.0)


class GainParams(_Model):
    """Controller gains (section 4.4): PID on joint position error giving a velocity command at
    250 Hz, PI for the stage. Order: (stage, joint 1, joint 2). Tuned on the simulation."""

    rate_hz: float = Field(default=250.0, gt=0.0)
    deadline_tolerance_s: float = Field(
        default=0.001,
        gt=0.0,
        description="how late a period may start before it counts as a missed deadline",
    )
    kp_1_s: tuple[float, float, float] = (25.0, 20.0, 20.0)
    ki_1_s2: tuple[float, float, float] = (10.0, 5.0, 5.0)
    kd: tuple[float, float, float] = (0.0, 0.05, 0.05)
    integral_limit: tuple[float, float, float] = (0.05, 0.1, 0.1)
    velocity_feedforward: bool = True

    @model_validator(mode="after")
    def _check(self) -> GainParams:
        if self.kd[0] != 0.0:
            raise ValueError("the stage runs a PI controller: kd[0] must be 0")
        if min(self.kp_1_s) <= 0 or min(self.ki_1_s2) < 0 or min(self.integral_limit) < 0:
            raise ValueError("gains must be kp > 0, ki >= 0, integral_limit >= 0")
        return self


class SupervisorParams(_Model):
    """Safety limits the supervisor enforces."""

    heartbeat_timeout_s: float = Field(default=0.5, gt=0.0)
    feedback_timeout_s: float = Field(default=0.05, gt=0.0)
    joint_limit_margin_rad: float = Field(default=0.05, ge=0.0)
    stage_limit_margin_m: float = Field(default=0.01, ge=0.0)
    velocity_margin: float = Field(default=1.25, ge=1.0, description="x the velocity limit")
    effort_limit_fraction: float = Field(default=1.05, gt=0.0, description="x cont. torque")
    stall_effort_fraction: float = Field(default=0.85, gt=0.0, le=1.0)
    stall_speed_rad_s: float = Field(default=0.05, gt=0.0)
    stall_time_s: float = Field(default=0.2, gt=0.0)
    needle_max_force_n: float = Field(default=210.0, gt=0.0, description="Table 4.5: > 200 N")


class GripperParams(_Model):
    """Ball-screw plunger, fingers, v-block and needle (section 4.5, Table 4.5).

    Capture range (section 4.5: "a v-block was designed to center the stalk relative to the
    end-effector"): the closing fingers sweep a stalk into the V, so a stalk is gripped and
    centred when its axis lies, in the gripper's frame, up to ``capture_depth_m`` in front of
    the v-block centre (out along the approach; an assumption: the fingers' reach beyond the
    V, the thesis gives no figure) or ``capture_margin_m`` behind it, and sideways within
    ``open_gap_m / 2 - radius - capture_margin_m`` (between the open fingers). A grasp point on
    the near surface of a 30 mm stalk (its axis 15 mm further out) is therefore captured; one
    beside the stalk by more than the lateral slack is not.
    """

    travel_m: float = Field(default=0.080, gt=0.0, description="Table 4.5: 80 mm")
    max_speed_m_s: float = Field(default=0.10, gt=0.0, description="80 mm in 0.8 s (< 1 s)")
    stall_force_n: float = Field(default=250.0, gt=0.0, description="Table 4.5: > 200 N")
    open_gap_m: float = Field(default=0.060, gt=0.0, description="finger gap when open")
    gap_per_travel: float = Field(default=1.0, gt=0.0, description="gap closed per m of plunger")
    switch_travel_m: float = Field(default=0.0005, ge=0.0, description="v-block push to close")
    needle_standoff_m: float = Field(default=0.002, ge=0.0, description="needle to rind at contact")
    needle_length_m: float = Field(default=0.015, gt=0.0)
    needle_diameter_m: float = Field(default=0.003, gt=0.0)
    encoder_resolution_m: float = Field(default=1e-5, gt=0.0)
    capture_margin_m: float = Field(default=0.004, ge=0.0, description="v-block centring slack")
    capture_depth_m: float = Field(
        default=0.025, ge=0.0, description="stalk axis this far in front of the v-block centre"
    )

    @model_validator(mode="after")
    def _check(self) -> GripperParams:
        if self.open_gap_m / self.gap_per_travel >= self.travel_m:
            raise ValueError("the fingers must close within the plunger travel")
        return self


class LoadCellParams(_Model):
    """Futek LLB215 through the LabJack amplifier (section 4.5): 222 N, 0.25 N resolution."""

    full_scale_n: float = Field(default=222.0, gt=0.0)
    resolution_n: float = Field(default=0.25, gt=0.0)
    noise_sd_n: float = Field(default=0.15, ge=0.0)
    sample_rate_hz: float = Field(default=2000.0, gt=0.0)


class PenetrometerParams(_Model):
    """The gripping and needle routine (sections 4.5-4.6)."""

    close_speed_m_s: float = Field(default=0.10, gt=0.0)
    min_stalk_diameter_m: float = Field(
        default=0.008, gt=0.0, description="thinner than this is a leaf, not a stalk"
    )
    needle_speed_m_s: float = Field(default=0.010, gt=0.0)
    open_speed_m_s: float = Field(default=0.10, gt=0.0)
    puncture_drop_fraction: float = Field(default=0.3, gt=0.0, lt=1.0)
    min_peak_force_n: float = Field(default=2.0, gt=0.0)
    after_puncture_m: float = Field(default=0.001, ge=0.0)
    plunger_stall_speed_m_s: float = Field(default=0.002, gt=0.0)
    plunger_stall_time_s: float = Field(default=0.1, gt=0.0)
    phase_timeout_s: float = Field(default=5.0, gt=0.0)


class RobotConfig(_Model):
    """Everything the control stack needs, in one JSON-round-trippable model."""

    arm: ArmParams = ArmParams()
    stage: StageParams = StageParams()
    trajectory: TrajectoryParams = TrajectoryParams()
    gains: GainParams = GainParams()
    supervisor: SupervisorParams = SupervisorParams()
    gripper: GripperParams = GripperParams()
    loadcell: LoadCellParams = LoadCellParams()
    penetrometer: PenetrometerParams = PenetrometerParams()

    @property
    def period_s(self) -> float:
        return 1.0 / self.gains.rate_hz

    def velocity_limits(self) -> tuple[float, float, float]:
        """(stage m/s, joint 1 rad/s, joint 2 rad/s) hardware limits."""
        v1, v2 = self.arm.velocity_limit_rad_s
        return (self.stage.max_speed_m_s, v1, v2)

    def accel_limits(self) -> tuple[float, float, float]:
        a1, a2 = self.arm.accel_limit_rad_s2
        return (self.stage.max_accel_m_s2, a1, a2)
