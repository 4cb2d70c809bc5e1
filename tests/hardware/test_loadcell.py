"""Load cell: zero/span calibration and conversion without hardware; clear errors without
the LJM library or the extra."""

import sys
import time
import types

import numpy as np
import pytest

from hardware import loadcell
from hardware.clock import RealClock, SimClock
from hardware.interfaces import ForceSamples
from hardware.loadcell import LabJackLoadCell, LabJackParams, LoadCellCalibration, require_ljm
from pipeline.errors import StalkbotError


def test_zero_and_span_calibration() -> None:
    rng = np.random.default_rng(0)
    true_zero, true_span = 0.013, 98.0  # V, N/V
    unloaded = true_zero + 0.0005 * rng.standard_normal(500)
    loaded = true_zero + 50.0 / true_span + 0.0005 * rng.standard_normal(500)  # 50 N weight
    cal = LoadCellCalibration.from_two_points(unloaded, loaded, 50.0)
    assert cal.zero_v == pytest.approx(true_zero, abs=1e-4)
    assert cal.span_n_per_v == pytest.approx(true_span, rel=0.01)
    assert cal.force_n(true_zero + 1.0 / true_span) == pytest.approx(1.0, abs=0.1)
    drifted = cal.zeroed(unloaded + 0.002)
    assert drifted.span_n_per_v == cal.span_n_per_v
    assert drifted.zero_v == pytest.approx(true_zero + 0.002, abs=1e-4)
    assert LoadCellCalibration.model_validate_json(cal.model_dump_json()) == cal


def test_default_calibration_maps_full_scale() -> None:
    assert LoadCellCalibration().force_n(2.0) == pytest.approx(222.0)


def test_bad_calibration_inputs() -> None:
    with pytest.raises(StalkbotError, match="known force"):
        LoadCellCalibration.from_two_points([0.1, 0.1], [0.1, 0.1], 50.0)
    with pytest.raises(StalkbotError, match="finite"):
        LoadCellCalibration().zeroed(np.array([np.nan]))


def _fake_ljm(volts_per_read: np.ndarray) -> types.SimpleNamespace:
    """Stands in for the LabJack device (not the code under test): a stream of known volts."""
    calls: dict[str, object] = {}

    def stream_read(handle: int):
        time.sleep(0.004)
        return list(volts_per_read), 0, 0

    return types.SimpleNamespace(
        calls=calls,
        openS=lambda *a: calls.setdefault("open", a) and 7,
        eWriteName=lambda h, name, value: calls.setdefault(name, value),
        nameToAddress=lambda name: (0, 3),
        eStreamStart=lambda h, spr, n, addrs, rate: rate,
        eStreamRead=stream_read,
        eStreamStop=lambda h: calls.setdefault("stopped", True),
        close=lambda h: calls.setdefault("closed", True),
    )


def _read_at_least(cell: LabJackLoadCell, n: int, timeout_s: float = 5.0) -> ForceSamples:
    """Samples read until there are ``n`` (the reader thread may lag on a busy machine)."""
    t, f = [], []
    deadline = time.monotonic() + timeout_s
    while sum(len(x) for x in f) < n and time.monotonic() < deadline:
        time.sleep(0.005)
        s = cell.read()
        t.append(s.t_s)
        f.append(s.force_n)
    return ForceSamples(np.concatenate(t), np.concatenate(f))


def test_stream_conversion_with_a_stand_in_device(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _fake_ljm(np.full(8, 0.5))
    monkeypatch.setattr(loadcell, "require_ljm", lambda: fake)
    clock = RealClock()
    cal = LoadCellCalibration(zero_v=0.25, span_n_per_v=100.0)
    cell = LabJackLoadCell(clock, cal, LabJackParams(scan_rate_hz=2000.0))
    try:
        assert fake.calls["AIN0_RANGE"] == 10.0
        s = _read_at_least(cell, 16)
        assert np.allclose(s.force_n, 25.0)
        assert np.allclose(np.diff(s.t_s), 1 / 2000.0)
        cell.zero(0.02)  # waits for 40 samples however late the reader thread runs
        assert cell.calibration.zero_v == pytest.approx(0.5)
        assert np.allclose(_read_at_least(cell, 8).force_n, 0.0)
    finally:
        cell.close()
    assert fake.calls["stopped"] and fake.calls["closed"]
    assert not cell._thread.is_alive()


def test_missing_ljm_library_is_a_clear_error() -> None:
    # labjack-ljm is the optional extra 'labjack', not a test extra: without it there is no
    # wrapper to find the C library missing (test_missing_extra_is_a_clear_error covers that).
    ljm = pytest.importorskip(
        "labjack.ljm",
        reason="labjack-ljm (the optional extra 'labjack', pip install -e '.[labjack]') is not "
        "installed; the error without it is test_missing_extra_is_a_clear_error's",
    )
    if getattr(ljm.ljm, "_staticLib", None) is not None:
        pytest.skip("the LJM C library is installed here, so it cannot be missing")
    with pytest.raises(StalkbotError, match="LJM C library"):
        LabJackLoadCell(SimClock())


def test_missing_extra_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "labjack", None)
    with pytest.raises(StalkbotError, match=r"optional extra 'labjack'"):
        require_ljm()
