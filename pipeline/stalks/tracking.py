"""Continuous evaluation (thesis 6.2.2): stalks tracked along a row, and the row's stalk map.

The robot stitches a cloud every few frames as it drives; neighbouring clouds overlap, so one
stalk is detected in several of them. Given every cloud's detections in a common world frame
(+z up, ground near z = 0; place them with the clouds' poses), :func:`track_stalks` merges the
detections of one stalk into a :class:`Track`: clouds are taken in order and each cloud's
detections are assigned one-to-one (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) to
the tracks seen so far, by the horizontal distance between their axes at two reference heights;
a detection farther than ``merge_m`` from every track starts a new one. A track's axis is the
mean of its detections' axes at those heights, so it sharpens as it grows. A stalk counts once
however often it was seen; as in the thesis, once is enough (``min_observations = 1``).

:func:`stalk_map` turns the tracks into what a breeder wants: stalks per metre along the row and
each stalk's position and diameter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, Field

from pipeline.results import Stalk
from pipeline.stalks.params import TrackParams


@dataclass
class Track:
    """One stalk seen in one or more clouds (world frame, metres).

    Attributes:
        id: track number, in order of first sighting.
        low, high: (2,) mean horizontal position of the axis at the two reference heights.
        observations: (cloud index, detection index) of every detection merged into it.
        stalks: those detections.
    """

    id: int
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    observations: list[tuple[int, int]] = field(default_factory=list)
    stalks: list[Stalk] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.stalks)

    def add(self, cloud: int, index: int, stalk: Stalk, low: ArrayLike, high: ArrayLike) -> None:
        n = len(self.stalks)
        self.low = (self.low * n + np.asarray(low)) / (n + 1)
        self.high = (self.high * n + np.asarray(high)) / (n + 1)
        self.observations.append((cloud, index))
        self.stalks.append(stalk)

    @property
    def radius_m(self) -> float | None:
        """Median of the detections' radii, or None if none had one."""
        r = [s.radius for s in self.stalks if s.radius is not None]
        return float(np.median(r)) if r else None

    def stalk(self, params: TrackParams) -> Stalk:
        """The merged stalk: the mean axis from the lowest base to the highest top seen."""
        d = np.append(self.high - self.low, params.high_m - params.low_m)

        def at(z: float) -> tuple[float, float, float]:
            xy = self.low + (z - params.low_m) / d[2] * d[:2]
            return (float(xy[0]), float(xy[1]), float(z))

        z_base = min(min(s.base[2], s.top[2]) for s in self.stalks)
        z_top = max(max(s.base[2], s.top[2]) for s in self.stalks)
        return Stalk(base=at(z_base), top=at(z_top), radius=self.radius_m, score=self.count)


def axis_at(stalks: Sequence[Stalk], z: float) -> NDArray[np.float64]:
    """(N, 2) horizontal positions where the stalks' axis lines cross height ``z``."""
    if not stalks:
        return np.empty((0, 2))
    b = np.array([s.base for s in stalks], dtype=np.float64)
    t = np.array([s.top for s in stalks], dtype=np.float64)
    d = t - b
    dz = np.where(np.abs(d[:, 2]) > 1e-9, d[:, 2], np.nan)  # horizontal axes never match
    return b[:, :2] + ((z - b[:, 2]) / dz)[:, None] * d[:, :2]


def track_stalks(
    detections: Sequence[Sequence[Stalk]], params: TrackParams | None = None
) -> list[Track]:
    """Merge per-cloud detections (world frame, clouds in driving order) into tracks."""
    # Imported here: SciPy's optimiser is slow to import, and the server imports TrackParams (the
    # row map's request model) at start-up without tracking anything.
    from scipy.optimize import linear_sum_assignment

    p = params or TrackParams()
    tracks: list[Track] = []
    for ci, dets in enumerate(detections):
        if not dets:
            continue
        lo, hi = axis_at(dets, p.low_m), axis_at(dets, p.high_m)
        valid = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
        assigned = np.full(len(dets), -1)
        if tracks:
            tlo = np.array([t.low for t in tracks])
            thi = np.array([t.high for t in tracks])
            cost = 0.5 * (
                np.linalg.norm(lo[:, None] - tlo[None], axis=2)
                + np.linalg.norm(hi[:, None] - thi[None], axis=2)
            )
            cost = np.where(np.isfinite(cost), cost, np.inf)
            big = np.where(cost <= p.merge_m, cost, 1e6)
            rows, cols = linear_sum_assignment(big)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] <= p.merge_m:
                    assigned[r] = c
        for di, stalk in enumerate(dets):
            if not valid[di]:
                continue
            if assigned[di] < 0:
                tracks.append(Track(len(tracks), lo[di].copy(), hi[di].copy()))
                assigned[di] = len(tracks) - 1
                tracks[-1].observations.append((ci, di))
                tracks[-1].stalks.append(stalk)
            else:
                tracks[assigned[di]].add(ci, di, stalk, lo[di], hi[di])
    return [t for t in tracks if t.count >= p.min_observations]


def tracked_stalks(tracks: Sequence[Track], params: TrackParams | None = None) -> list[Stalk]:
    """One stalk per track (world frame), to score with :func:`pipeline.evaluate.match_stalks`."""
    p = params or TrackParams()
    return [t.stalk(p) for t in tracks]


class MappedStalk(BaseModel):
    """One stalk of the row map: where it stands (m, world frame) and its diameter (m)."""

    x_m: float
    y_m: float
    along_row_m: float
    diameter_m: float | None
    observations: int


class StalkMap(BaseModel):
    """Stalk count and diameters along a row (the breeder's summary)."""

    length_m: float = Field(description="row length covered, along the row direction, m")
    count: int
    per_metre: float
    mean_diameter_m: float | None
    stalks: list[MappedStalk]


def stalk_map(
    tracks: Sequence[Track],
    *,
    row_direction: ArrayLike = (1.0, 0.0),
    extent_m: tuple[float, float] | None = None,
    row_halfwidth_m: float | None = None,
    params: TrackParams | None = None,
) -> StalkMap:
    """Count per metre and diameters of tracked stalks along ``row_direction`` (x-y).

    ``extent_m`` is the covered stretch as positions along the row (default: from the first to
    the last stalk); stalks outside it are left out. With ``row_halfwidth_m``, only stalks
    within that distance across the row of the median stalk are kept: the imaged row, not the
    one behind it that the camera also sees (most stalks found are in the imaged row).
    """
    p = params or TrackParams()
    u = np.asarray(row_direction, dtype=np.float64)[:2]
    u = u / np.linalg.norm(u)
    rows: list[MappedStalk] = []
    for t in sorted(tracks, key=lambda t: float(t.low @ u)):
        ground = t.low - p.low_m / (p.high_m - p.low_m) * (t.high - t.low)
        r = t.radius_m
        rows.append(
            MappedStalk(
                x_m=float(ground[0]),
                y_m=float(ground[1]),
                along_row_m=float(ground @ u),
                diameter_m=None if r is None else 2.0 * r,
                observations=t.count,
            )
        )
    if row_halfwidth_m is not None and rows:
        across = np.array([(s.x_m, s.y_m) for s in rows]) @ np.array([-u[1], u[0]])
        near = np.abs(across - np.median(across)) <= row_halfwidth_m
        rows = [s for s, k in zip(rows, near, strict=True) if k]
    if extent_m is None:
        pos = [s.along_row_m for s in rows]
        extent_m = (min(pos), max(pos)) if pos else (0.0, 0.0)
    lo, hi = extent_m
    rows = [s for s in rows if lo <= s.along_row_m <= hi]
    length = max(0.0, extent_m[1] - extent_m[0])
    diam = [s.diameter_m for s in rows if s.diameter_m is not None]
    return StalkMap(
        length_m=length,
        count=len(rows),
        per_metre=len(rows) / length if length > 0 else 0.0,
        mean_diameter_m=float(np.mean(diam)) if diam else None,
        stalks=rows,
    )
