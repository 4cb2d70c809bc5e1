"""Configuration models: thesis defaults, JSON round trip, validation."""

import math

import pytest
from pydantic import ValidationError

from hardware.config import (
    X5_MOTORS,
    ArmParams,
    GripperParams,
    RobotConfig,
    StageParams,
)
from hardware.sim.backend import SimParams


def test_json_round_trip() -> None:
    cfg = RobotConfig()
    assert RobotConfig.model_validate_json(cfg.model_dump_json()) == cfg
    assert SimParams.model_validate_json(SimParams().model_dump_json()) == SimParams()


def test_thesis_defaults() -> None:
    cfg = RobotConfig()
    assert cfg.gains.rate_hz == 250.0
    assert (cfg.stage.max_speed_m_s, cfg.stage.max_accel_m_s2) == (1.6, 8.0)
    assert cfg.stage.max_z_m >= 1.5  # Table 4.2: 1.5 m into the canopy
    assert cfg.gripper.travel_m == 0.080 and cfg.gripper.travel_m / cfg.gripper.max_speed_m_s < 1
    assert (cfg.loadcell.full_scale_n, cfg.loadcell.resolution_n) == (222.0, 0.25)
    assert X5_MOTORS["X5-1"].continuous_torque_nm == 1.3
    assert X5_MOTORS["X5-9"].no_load_speed_rad_s == pytest.approx(14 * 2 * math.pi / 60)


@pytest.mark.parametrize(
    "make",
    [
        lambda: StageParams(min_z_m=1.0, max_z_m=0.5),
        lambda: ArmParams(theta2_min_rad=1.0, theta2_max_rad=-1.0),
        lambda: ArmParams(velocity_limit_rad_s=(4.0, 2.0)),  # above the X5-4 no-load speed
        lambda: GripperParams(open_gap_m=0.09),
        lambda: RobotConfig.model_validate({"arm": {"link1_length_m": -1}}),
        lambda: RobotConfig.model_validate({"arm": {"unknown_field": 1}}),
    ],
)
def test_invalid_configurations_are_refused(make) -> None:
    with pytest.raises(ValidationError):
        make()
