"""What an MCAP export (:mod:`.mcap_export`) is given besides the dataset's clouds and the
result: each cloud with its pose and time (:class:`CloudFrame`), labelled stalks
(:class:`LabelMark`) and penetrometer readings with their force traces (:class:`ForceTrace`).
Apart from the export so that the messages it is made of (:mod:`.foxglove_messages`) can take
them without importing the export.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import PointCloud

if TYPE_CHECKING:  # the dataset module loads OpenCV: imported when a dataset is exported
    from pipeline.twin.dataset import JointStates


@dataclass(frozen=True)
class CloudFrame:
    """One cloud to export: the cloud (or a function that reads it, so only one frame is in
    memory at a time), its pose ``T_world_sensor`` (4x4), its time (ns, or None) and index."""

    cloud: PointCloud | Callable[[], PointCloud]
    pose: NDArray[np.float64]
    stamp_ns: int | None = None
    index: int = 0

    def load(self) -> PointCloud:
        return self.cloud if isinstance(self.cloud, PointCloud) else self.cloud()


@dataclass(frozen=True)
class LabelMark:
    """A labelled stalk: axis ``base`` to ``top`` and radius (m) in the frame of dataset frame
    ``frame`` (None: the result's frame)."""

    base: tuple[float, float, float]
    top: tuple[float, float, float]
    radius_m: float
    label_id: int | None = None
    status: str = "accepted"
    frame: int | None = None


@dataclass(frozen=True)
class ForceTrace:
    """A penetrometer reading and its force trace (N at ``t_s`` seconds; empty for a manual
    reading); ``start_ns``: when the routine began (None: placed after the frames);
    ``joints``: the arm's joint states during the routine, stamped in nanoseconds on the force
    trace's clock (``t_s`` * 1e9), or None."""

    reading_id: int | None
    force_n: Sequence[float] = ()
    t_s: Sequence[float] = ()
    start_ns: int | None = None
    label_id: int | None = None
    peak_force_n: float | None = None
    diameter_m: float | None = None
    outcome: str | None = None
    joints: JointStates | None = None
