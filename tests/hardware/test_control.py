"""PID/PI axis controllers: step responses settle, anti-windup, bumpless activation."""

import numpy as np
import pytest

from hardware.config import GainParams
from hardware.control import AxisController

V_LIM = np.array([1.6, 2.0, 2.5])


def _simulate(ctrl: AxisController, q0: np.ndarray, q_ref: np.ndarray, steps: int, lag_s=0.02):
    """Velocity-commanded axes with a first-order velocity lag (a servo drive)."""
    dt = 0.004
    q, qd = q0.astype(float).copy(), np.zeros(3)
    hist = []
    for _ in range(steps):
        v = ctrl.update(q_ref, np.zeros(3), q, qd, dt)
        qd += (v - qd) * dt / lag_s
        q += qd * dt
        hist.append(q.copy())
    return np.array(hist)


def test_step_responses_settle() -> None:
    ctrl = AxisController(GainParams(), V_LIM)
    q0 = np.array([0.6, 3.14, 0.0])
    ctrl.activate(q0)
    ref = q0 + np.array([0.3, 0.5, -0.8])
    hist = _simulate(ctrl, q0, ref, 750)  # 3 s at 250 Hz
    err = np.abs(hist - ref)
    assert (err[-50:] < 1e-3).all()  # settled
    overshoot = np.max((hist - q0) / (ref - q0), axis=0) - 1.0
    assert (overshoot < 0.15).all()


def test_velocity_command_is_limited_and_integrator_does_not_wind_up() -> None:
    ctrl = AxisController(GainParams(), V_LIM)
    ctrl.activate(np.zeros(3))
    # a jammed axis: the error stays large for a long time
    for _ in range(2000):
        v = ctrl.update(np.array([1.0, 1.0, 1.0]), np.zeros(3), np.zeros(3), np.zeros(3), 0.004)
    assert (np.abs(v) <= V_LIM).all()
    g = GainParams()
    assert (np.abs(ctrl.ki * ctrl.integral) <= np.array(g.integral_limit) + 1e-12).all()
    ctrl.reset()
    assert not ctrl.integral.any()


def test_bumpless_activation_commands_nothing_at_the_measured_state() -> None:
    ctrl = AxisController(GainParams(), V_LIM)
    q = np.array([0.8, 2.0, -1.0])
    hold = ctrl.activate(q)
    assert np.array_equal(hold, q)
    v = ctrl.update(hold, np.zeros(3), q, np.zeros(3), 0.004)
    assert np.allclose(v, 0.0)


def test_stage_runs_pi_only() -> None:
    with pytest.raises(ValueError, match="PI"):
        GainParams(kd=(0.1, 0.05, 0.05))
