"""PRR kinematics: FK/IK round trip over the workspace, side rule, refusals with reasons."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import kinematics as kin
from hardware.config import ArmParams, StageParams

ARM, STAGE = ArmParams(), StageParams()


@settings(max_examples=300, deadline=None)
@given(
    r=st.floats(ARM.min_reach_m + 1e-4, ARM.max_reach_m - 1e-4),
    phi=st.floats(-math.pi, math.pi),
    z=st.floats(STAGE.min_z_m, STAGE.max_z_m),
)
def test_ik_fk_round_trip(r: float, phi: float, z: float) -> None:
    target = np.array([r * math.cos(phi), r * math.sin(phi), z])
    q = kin.solve(ARM, STAGE, target)
    assert np.allclose(kin.forward(ARM, STAGE, q), target, atol=1e-9)
    # Side rule: elbow left (theta2 < 0) for stalks left of the robot, right otherwise.
    assert (q[2] < 0) == (target[1] >= 0)
    assert ARM.theta1_min_rad <= q[1] <= ARM.theta1_max_rad


@settings(max_examples=100, deadline=None)
@given(
    t1=st.floats(0.3, 2 * math.pi - 0.3),
    t2=st.floats(0.6, 2.6),
    left=st.booleans(),
    z=st.floats(0.2, 1.4),
)
def test_fk_ik_round_trip_both_elbows(t1: float, t2: float, left: bool, z: float) -> None:
    # The joints drawn are within the joint and stage limits, so the one reason to refuse the
    # pose is its reach: the elbow's law of cosines gives it (0.18 m at t2 = 2.6 rad, 0.62 m,
    # past the 3 cm margin of full extension, below about t2 = 0.61 rad).
    assert ARM.theta1_min_rad < 0.3 and ARM.theta1_max_rad > 2 * math.pi - 0.3
    assert ARM.theta2_min_rad < -2.6 and ARM.theta2_max_rad > 2.6
    assert STAGE.min_z_m < 0.2 and STAGE.max_z_m > 1.4 and STAGE.tool_offset_m == 0.0
    l1, l2 = ARM.link1_length_m, ARM.link2_length_m
    reach = math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * math.cos(t2))
    q = np.array([z, t1, -t2 if left else t2])
    p = kin.forward(ARM, STAGE, q)
    assert math.hypot(p[0], p[1]) == pytest.approx(reach, abs=1e-12)
    batch = kin.inverse(ARM, STAGE, p[None], elbow="left" if left else "right")
    if reach > ARM.max_reach_m:
        assert batch.code[0] == kin.TOO_FAR and not batch.ok[0]
        return
    assert batch.ok[0] and reach >= ARM.min_reach_m
    assert np.allclose(kin.forward(ARM, STAGE, batch.q[0]), p, atol=1e-9)
    assert np.allclose(batch.q[0], q, atol=1e-7)


def test_batched_matches_single_and_flags_each_target() -> None:
    rng = np.random.default_rng(3)
    targets = rng.uniform([-0.8, -0.8, -0.2], [0.8, 0.8, 1.8], (2000, 3))
    targets[5] = np.nan
    batch = kin.inverse(ARM, STAGE, targets)
    assert batch.code[5] == kin.NOT_FINITE
    assert 0 < batch.ok.sum() < len(targets)
    for i in range(0, 2000, 97):
        if batch.ok[i]:
            assert np.allclose(kin.solve(ARM, STAGE, targets[i]), batch.q[i])
        else:
            with pytest.raises(kin.Unreachable):
                kin.solve(ARM, STAGE, targets[i])
    assert np.isnan(batch.q[~batch.ok]).all()


@pytest.mark.parametrize(
    ("target", "code", "words"),
    [
        ((0.7, 0.0, 0.6), kin.TOO_FAR, "reach"),
        ((ARM.link1_length_m + ARM.link2_length_m - 0.01, 0.0, 0.6), kin.TOO_FAR, "extension"),
        ((0.05, 0.05, 0.6), kin.TOO_CLOSE, "closer"),
        ((0.1, 0.38, 1.9), kin.STAGE_RANGE, "stroke"),
        ((0.1, 0.38, 0.0), kin.STAGE_RANGE, "stroke"),
        ((np.nan, 0.38, 0.6), kin.NOT_FINITE, "NaN"),
        ((0.1, np.inf, 0.6), kin.NOT_FINITE, "inf"),
    ],
)
def test_unreachable_targets_are_refused_with_the_reason(
    target: tuple[float, float, float], code: int, words: str
) -> None:
    with pytest.raises(kin.Unreachable) as info:
        kin.solve(ARM, STAGE, np.array(target))
    assert info.value.code == code
    assert words in str(info.value)
    assert "workspace" in str(info.value)


def test_reach_requirement_and_margin() -> None:
    # Table 4.2: grasp plants more than 0.5 m away; never at full extension.
    assert ARM.max_reach_m > 0.5
    kin.solve(ARM, STAGE, np.array([0.0, 0.52, 0.6]))
    with pytest.raises(ValueError, match=r"0\.5 m"):
        ArmParams(link1_length_m=0.25, link2_length_m=0.25)


def test_jacobian_matches_finite_differences() -> None:
    q = np.array([0.6, 2.1, -1.8])
    j = kin.jacobian_planar(ARM, q)
    eps = 1e-7
    for k in (1, 2):
        dq = np.zeros(3)
        dq[k] = eps
        num = (kin.forward(ARM, STAGE, q + dq) - kin.forward(ARM, STAGE, q - dq))[:2] / (2 * eps)
        assert np.allclose(j[:, k - 1], num, atol=1e-6)
