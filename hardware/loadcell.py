"""The needle's load cell (Futek LLB215, 222 N) read through a LabJack amplifier/ADC in stream
mode (optional extra ``labjack``: ``pip install 'stalkbot[labjack]'`` plus LabJack's LJM C
library), and its zero/span calibration.

:class:`LoadCellCalibration` is plain arithmetic (volts to newtons) so it can be tested and
used without hardware; :class:`LabJackLoadCell` implements :class:`hardware.interfaces.LoadCell`.
"""

from __future__ import annotations

import threading
from types import ModuleType

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware.clock import Clock
from hardware.interfaces import ForceSamples
from pipeline.errors import StalkbotError


class LoadCellCalibration(BaseModel):
    """force_n = span_n_per_v * (volts - zero_v). The default span maps an assumed 2.0 V
    amplified full-scale output to the LLB215's 222 N; calibrate it with a known weight."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    zero_v: float = 0.0
    span_n_per_v: float = Field(default=222.0 / 2.0, description="N per volt")

    def force_n(self, volts: np.ndarray | float) -> np.ndarray:
        return self.span_n_per_v * (np.asarray(volts, dtype=np.float64) - self.zero_v)

    def zeroed(self, unloaded_volts: np.ndarray) -> LoadCellCalibration:
        """The same span with the zero taken from samples of the unloaded cell."""
        v = np.asarray(unloaded_volts, dtype=np.float64)
        if v.size == 0 or not np.isfinite(v).all():
            raise StalkbotError("zeroing the load cell needs finite samples of the unloaded cell")
        return self.model_copy(update={"zero_v": float(v.mean())})

    @staticmethod
    def from_two_points(
        unloaded_volts: np.ndarray, loaded_volts: np.ndarray, known_force_n: float
    ) -> LoadCellCalibration:
        """Zero and span from samples with no load and with a known force (e.g. a weight)."""
        v0 = float(np.mean(unloaded_volts))
        v1 = float(np.mean(loaded_volts))
        if known_force_n <= 0 or abs(v1 - v0) < 1e-6:
            raise StalkbotError(
                "span calibration needs a positive known force that changes the output voltage"
            )
        return LoadCellCalibration(zero_v=v0, span_n_per_v=known_force_n / (v1 - v0))


class LabJackParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    device_type: str = "ANY"
    connection_type: str = "ANY"
    identifier: str = "ANY"
    channel: str = "AIN0"
    range_v: float = Field(default=10.0, gt=0.0)
    scan_rate_hz: float = Field(default=2000.0, gt=0.0, description=">= 1 kHz for the trace")
    scans_per_read: int = Field(default=8, gt=0, description="4 ms of samples at 2 kHz")


def require_ljm() -> ModuleType:
    """``labjack.ljm`` with its C library loaded, or a clear error saying what is missing."""
    try:
        from labjack import ljm
    except ImportError as exc:
        raise StalkbotError(
            "the load-cell backend needs the optional extra 'labjack' (labjack-ljm): "
            "pip install 'stalkbot[labjack]'"
        ) from exc
    if getattr(ljm.ljm, "_staticLib", None) is None:
        raise StalkbotError(
            "the LabJack LJM C library (libLabJackM) is not installed: labjack-ljm is only "
            "its Python wrapper; install LJM from labjack.com/ljm"
        )
    return ljm


class LabJackLoadCell:
    """Streams one analogue input on a reader thread (``eStreamRead`` blocks until a packet is
    full) and converts it with a :class:`LoadCellCalibration`; :meth:`read` never blocks."""

    def __init__(
        self,
        clock: Clock,
        calibration: LoadCellCalibration | None = None,
        params: LabJackParams | None = None,
    ) -> None:
        self._ljm = ljm = require_ljm()
        self.params = p = params or LabJackParams()
        self.calibration = calibration or LoadCellCalibration()
        self._clock = clock
        self._handle = ljm.openS(p.device_type, p.connection_type, p.identifier)
        ljm.eWriteName(self._handle, f"{p.channel}_RANGE", p.range_v)
        address = ljm.nameToAddress(p.channel)[0]
        self.rate_hz = float(
            ljm.eStreamStart(self._handle, p.scans_per_read, 1, [address], p.scan_rate_hz)
        )
        self._lock = threading.Lock()
        self._t: list[np.ndarray] = []
        self._v: list[np.ndarray] = []
        self._running = True
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        t_next = self._clock.now()
        while self._running:
            try:
                data, _, _ = self._ljm.eStreamRead(self._handle)
            except Exception as exc:  # the device went away: report it on the next read
                self._error = exc
                return
            v = np.asarray(data, dtype=np.float64)
            t = t_next + np.arange(v.size) / self.rate_hz
            t_next = t_next + v.size / self.rate_hz
            with self._lock:
                self._t.append(t)
                self._v.append(v)

    def _drain(self) -> tuple[np.ndarray, np.ndarray]:
        if self._error is not None:
            raise StalkbotError(f"LabJack stream stopped: {self._error}")
        with self._lock:
            t, v, self._t, self._v = self._t, self._v, [], []
        if not v:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(t), np.concatenate(v)

    def read(self) -> ForceSamples:
        t, v = self._drain()
        return ForceSamples(t, self.calibration.force_n(v))

    def zero(self, duration_s: float = 0.1, timeout_s: float = 1.0) -> None:
        """Average ``duration_s`` worth of samples of the unloaded cell as the new zero.

        Waits up to ``timeout_s`` beyond ``duration_s`` for that many samples to arrive (the
        reader thread can lag on a busy computer); with none by then it is an error.
        """
        self._drain()
        need = max(1, round(duration_s * self.rate_hz))
        deadline = self._clock.now() + duration_s + timeout_s
        self._clock.sleep_until(self._clock.now() + duration_s)
        chunks, count = [], 0
        while True:
            _, v = self._drain()
            chunks.append(v)
            count += v.size
            if count >= need or self._clock.now() >= deadline:
                break
            self._clock.sleep_until(self._clock.now() + 0.005)
        self.calibration = self.calibration.zeroed(np.concatenate(chunks))

    def close(self) -> None:
        self._running = False
        self._ljm.eStreamStop(self._handle)
        self._thread.join(timeout=1.0)
        self._ljm.close(self._handle)
