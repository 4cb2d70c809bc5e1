"""What a backend provides: the joint group, the linear stage, the plunger, the v-block switch
and the load cell. The control stack above talks only to these protocols, so the simulation and
the real machine (HEBI modules, LabJack load cell) are interchangeable.

All commands are velocities (SI units); feedback carries the backend's timestamp so staleness
can be detected. ``feedback`` returns None when nothing arrived within the timeout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class JointFeedback:
    """Rotary joints: positions (rad), velocities (rad/s), efforts (N m), at ``t_s``."""

    t_s: float
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort_nm: np.ndarray


@dataclass(frozen=True)
class AxisFeedback:
    """One linear axis (stage or plunger): position (m), velocity (m/s), force (N)."""

    t_s: float
    position_m: float
    velocity_m_s: float
    force_n: float


@dataclass(frozen=True)
class ForceSamples:
    """Load-cell samples since the last read: times (s) and forces (N)."""

    t_s: np.ndarray
    force_n: np.ndarray


class JointGroup(Protocol):
    """The arm's rotary joints (two HEBI X5 modules)."""

    @property
    def size(self) -> int: ...

    def feedback(self, timeout_s: float) -> JointFeedback | None: ...

    def command(self, velocity_rad_s: np.ndarray, position_rad: np.ndarray | None = None) -> None:
        """Velocity command; a position reference too if the backend's modules use one."""

    def stop(self) -> None:
        """Command zero velocity now (the e-stop path; on HEBI also the M-stop strategy)."""


class LinearAxis(Protocol):
    """A velocity-commanded linear axis: the stage or the plunger."""

    def feedback(self, timeout_s: float) -> AxisFeedback | None: ...

    def command(self, velocity_m_s: float) -> None: ...


class ContactSwitch(Protocol):
    """The v-block circuit: closed when the v-block is pushed back by a stalk."""

    def closed(self) -> bool: ...


class LoadCell(Protocol):
    """The needle's load cell, sampled continuously."""

    def read(self) -> ForceSamples:
        """Samples since the previous read (may be empty)."""

    def zero(self) -> None:
        """Take the current reading as zero force."""


class Backend(Protocol):
    """A whole robot: what :class:`hardware.robot.Robot` drives."""

    joints: JointGroup
    stage: LinearAxis
    plunger: LinearAxis
    vblock: ContactSwitch
    loadcell: LoadCell

    def close(self) -> None: ...
