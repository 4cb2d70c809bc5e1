"""The row stalk map: stalk positions, diameters, count per metre and gaps along a row.

From a traversal, pipeline B's continuous mode (thesis 6.2.2, :mod:`pipeline.stalks.tracking`):
each dataset's frames are stitched every ``stride`` frames over ``window`` frames (ICP from
odometry, or placed by their poses), pipeline B runs on each stitched cloud, its stalks go to
the world frame by the window's first pose, and the stalks of every cloud of every dataset are
tracked into one stalk each. A row may span several datasets, given in order along it (twin
captures at successive x, the robot's drives); their frames share the world frame of their
poses (T_world_sensor), so datasets from different worlds cannot be combined: twin fields of
different seeds, or paths too far apart along or across the row, are refused.

The row's axis is the direction the cameras drove: each dataset's principal direction of its
camera positions, averaged by length (+x in the twin's world, wherever the robot drove
otherwise); positions along it start at the first camera position, lateral offsets are from
the first dataset's path, to the left of the driving direction (the twin camera looks left,
to +y, at the imaged row 0.5 m away). The *covered* stretch is what the cameras passed: each
dataset's span of camera positions, merged where they overlap or lie a frame step apart (one
drive in two captures). Only stalks of the imaged
row (within ``row_halfwidth_m`` across of the median stalk: the row behind shows too) standing
in the covered stretch count. Counts per metre are over bins of ``bin_m``, each divided by its
covered length. A gap is two consecutive stalks at least ``min_gap_m`` apart within one covered
stretch (an uncovered stretch is no gap of the row; nor is the stretch before the first stalk
or after the last, which may continue past the capture).

:func:`write_csv` writes the per-stalk table; :func:`pipeline.stalks.rowmap_plot.plot_png` draws
positions and diameters along the row over the counts per metre.
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field

from pipeline.cloud import atomic_write
from pipeline.errors import Cancelled, StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import Stalk
from pipeline.stalks.params import DEFAULT_SET, PARAMETER_SETS, RowMapParams
from pipeline.stalks.tracking import Track, axis_at, track_stalks

if TYPE_CHECKING:
    from pipeline.twin.dataset import TwinDataset, TwinFrame

F64 = NDArray[np.float64]


class RowStalk(BaseModel):
    """One stalk of the row: along the row and across it from the path (m), where in the world
    (m), its diameter (mm; the median of its detections'), the height it was seen over (m) and
    in how many clouds (its confidence)."""

    id: int
    along_m: float
    lateral_m: float
    x_m: float
    y_m: float
    diameter_mm: float | None
    seen_height_m: float
    observations: int
    spacing_m: float | None = Field(description="to the next stalk along the row, m")


class RowBin(BaseModel):
    """Stalks counted over ``[start_m, end_m)`` of the row, per covered metre."""

    start_m: float
    end_m: float
    covered_m: float
    count: int
    per_metre: float | None


class RowGap(BaseModel):
    """Consecutive stalks at least ``min_gap_m`` apart: ``after_id`` at ``start_m``."""

    start_m: float
    end_m: float
    length_m: float
    after_id: int
    before_id: int


class RowMap(BaseModel):
    """A row's stalk map (module docstring); positions along the row from ``origin_xy``
    (world, m) in ``direction_xy``."""

    origin_xy: tuple[float, float]
    direction_xy: tuple[float, float]
    covered: list[tuple[float, float]]
    length_m: float
    count: int
    per_metre: float
    mean_diameter_mm: float | None
    stalks: list[RowStalk]
    bins: list[RowBin]
    gaps: list[RowGap]
    datasets: int = 0
    frames: int = 0
    clouds: int = 0
    detections: int = 0
    warnings: list[str] = Field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The figures of the map in one flat dict (the command's line, the console's table)."""
        return {
            "length_m": round(self.length_m, 3),
            "stalks": self.count,
            "stalks_per_metre": round(self.per_metre, 3),
            "mean_diameter_mm": None
            if self.mean_diameter_mm is None
            else round(self.mean_diameter_mm, 2),
            "gaps": len(self.gaps),
            "longest_gap_m": round(max((g.length_m for g in self.gaps), default=0.0), 3),
            "datasets": self.datasets,
            "frames": self.frames,
            "clouds": self.clouds,
        }


# -- the row's axis and what the cameras covered ---------------------------------------------


def _principal(q: F64) -> tuple[F64, float]:
    """The principal direction of positions (N, 2), from the first towards the last, and their
    span along it."""
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c, full_matrices=False)
    u = vt[0] / np.linalg.norm(vt[0])
    if (q[-1] - q[0]) @ u < 0:
        u = -u
    along = (q - c) @ u
    return u, float(along.max() - along.min())


def row_axis(paths: Sequence[F64]) -> tuple[F64, F64]:
    """(origin, unit direction) in x-y of the datasets' camera positions (each (N, 2)).

    The direction is the mean of each dataset's principal direction weighted by its span, not
    the principal direction of all positions: two short paths side by side would turn that one
    across the row. (Datasets of one frame each: the principal direction of all of them.) The
    origin is on the first dataset's path, at the least position along the row."""
    ref: F64 | None = None
    total = np.zeros(2)
    for q in paths:
        if len(q) < 2:
            continue
        u, span = _principal(q)
        ref = u if ref is None else ref
        total += (u if u @ ref >= 0 else -u) * span
    allq = np.vstack(paths)
    if np.linalg.norm(total) < 1e-6:
        total, span = _principal(allq) if len(allq) > 1 else (np.zeros(2), 0.0)
        if span < 1e-6:
            raise StalkbotError("the frames were all taken at one place; a row map needs frames "
                                "taken along the row")  # fmt: skip
    u = total / np.linalg.norm(total)
    c = paths[0].mean(axis=0)
    return c + u * float(((allq - c) @ u).min()), u


def covered_stretches(
    spans: Sequence[tuple[float, float]], join_m: float = 0.0
) -> list[tuple[float, float]]:
    """The spans (start, end along the row) merged where they overlap or are at most
    ``join_m`` apart, in order."""
    out: list[list[float]] = []
    for lo, hi in sorted(spans):
        if out and lo <= out[-1][1] + join_m:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(a, b) for a, b in out]


def _overlap(a: float, b: float, stretches: Sequence[tuple[float, float]]) -> float:
    return sum(max(0.0, min(b, hi) - max(a, lo)) for lo, hi in stretches)


def _inside(x: float, stretches: Sequence[tuple[float, float]]) -> int:
    """Index of the stretch holding ``x``, or -1."""
    for i, (lo, hi) in enumerate(stretches):
        if lo - 1e-9 <= x <= hi + 1e-9:
            return i
    return -1


def _bins(along: F64, stretches: Sequence[tuple[float, float]], bin_m: float) -> list[RowBin]:
    start, end = stretches[0][0], stretches[-1][1]
    edges = [*np.arange(start, end, bin_m).tolist(), end]
    if len(edges) > 2 and edges[-1] - edges[-2] < 0.5 * bin_m:
        del edges[-2]  # a short tail joins the last bin: a few cm would make a spike
    bins = []
    for k, (a, b) in enumerate(itertools.pairwise(edges)):
        last = k == len(edges) - 2
        n = int(((along >= a) & ((along <= b) if last else (along < b))).sum())
        cov = _overlap(a, b, stretches)
        bins.append(RowBin(start_m=float(a), end_m=float(b), covered_m=cov, count=n,
                           per_metre=n / cov if cov > 1e-9 else None))  # fmt: skip
    return bins


def map_from_tracks(
    tracks: Sequence[Track],
    spans: Sequence[tuple[float, float]],
    origin: F64,
    direction: F64,
    params: RowMapParams | None = None,
) -> RowMap:
    """The map of tracked stalks (world frame) over the covered ``spans`` (along the row from
    ``origin`` in ``direction``, x-y); see the module docstring for what counts."""
    p = params or RowMapParams()
    u = np.asarray(direction, dtype=np.float64)[:2]
    u = u / np.linalg.norm(u)
    n = np.array([-u[1], u[0]])
    o = np.asarray(origin, dtype=np.float64)[:2]
    stretches = covered_stretches(spans)
    merged = [t.stalk(p.track) for t in tracks]
    ground = axis_at(merged, 0.0)  # where each axis meets the ground (the world's z = 0)
    keep = np.isfinite(ground).all(axis=1)
    along, across = (ground - o) @ u, (ground - o) @ n
    if p.row_halfwidth_m is not None and keep.any():
        keep &= np.abs(across - np.median(across[keep])) <= p.row_halfwidth_m
    keep &= np.array([_inside(a, stretches) >= 0 for a in along], dtype=bool)
    idx = sorted(np.flatnonzero(keep), key=lambda i: along[i])
    rows: list[RowStalk] = []
    for k, i in enumerate(idx):
        r, s = tracks[i].radius_m, merged[i]
        nxt = float(along[idx[k + 1]] - along[i]) if k + 1 < len(idx) else None
        rows.append(RowStalk(id=k + 1, along_m=float(along[i]), lateral_m=float(across[i]),
                             x_m=float(ground[i, 0]), y_m=float(ground[i, 1]),
                             diameter_mm=None if r is None else 2000.0 * r,
                             seen_height_m=abs(s.top[2] - s.base[2]), observations=tracks[i].count,
                             spacing_m=nxt))  # fmt: skip
    gaps = [
        RowGap(
            start_m=a.along_m,
            end_m=b.along_m,
            length_m=b.along_m - a.along_m,
            after_id=a.id,
            before_id=b.id,
        )
        for a, b in itertools.pairwise(rows)
        if b.along_m - a.along_m >= p.min_gap_m
        and _inside(a.along_m, stretches) == _inside(b.along_m, stretches)
    ]
    length = sum(hi - lo for lo, hi in stretches)
    diam = [s.diameter_mm for s in rows if s.diameter_mm is not None]
    pos = np.array([s.along_m for s in rows])
    return RowMap(
        origin_xy=(float(o[0]), float(o[1])),
        direction_xy=(float(u[0]), float(u[1])),
        covered=stretches,
        length_m=length,
        count=len(rows),
        per_metre=len(rows) / length if length > 0 else 0.0,
        mean_diameter_mm=float(np.mean(diam)) if diam else None,
        stalks=rows,
        bins=_bins(pos, stretches, p.bin_m) if stretches else [],
        gaps=gaps,
    )


# -- from datasets -----------------------------------------------------------------------------


def _same_world(datasets: Sequence[TwinDataset]) -> None:
    """Refuse datasets that cannot share a world: twins of different fields, a twin and a
    recording."""

    def field(ds: TwinDataset) -> tuple[Any, ...] | None:
        gen = ds.manifest.generator or {}
        if gen.get("name") != "stalkbot twin":
            return None
        return (ds.manifest.profile, ds.manifest.seed, gen.get("row_length_m"))

    first = field(datasets[0])
    for ds in datasets[1:]:
        other = field(ds)
        if (first is None) != (other is None):
            raise StalkbotError(f"{datasets[0].root} and {ds.root}: a twin field and a recording "
                                "do not share a world; map them separately")  # fmt: skip
        if first is not None and other != first:
            raise StalkbotError(
                f"{datasets[0].root} and {ds.root} are different twin fields (profile, seed, row "
                f"length {first} and {other}); a row map combines captures of one field"
            )


def dataset_spans(
    datasets: Sequence[TwinDataset], params: RowMapParams | None = None
) -> tuple[F64, F64, list[tuple[float, float]]]:
    """The row's origin and direction from every frame's camera position, and the stretches
    the datasets cover along it: each one's span of camera positions, joined where they
    overlap or the next starts within 1.5 of their median frame step (one drive split in
    two). Datasets too far apart along or across the row are refused."""
    p = params or RowMapParams()
    if not datasets:
        raise StalkbotError("give at least one dataset of the row")
    _same_world(datasets)
    xy = [np.array([f.pose[:2, 3] for f in ds.frames]) for ds in datasets]
    origin, u = row_axis(xy)
    n = np.array([-u[1], u[0]])
    spans = [(float(((q - origin) @ u).min()), float(((q - origin) @ u).max())) for q in xy]
    paths = [float(np.median((q - origin) @ n)) for q in xy]
    for ds, path in zip(datasets[1:], paths[1:], strict=True):
        if abs(path - paths[0]) > p.max_path_offset_m:
            raise StalkbotError(
                f"{ds.root}: its path is {abs(path - paths[0]):.2f} m across the row from "
                f"{datasets[0].root}'s (at most {p.max_path_offset_m:g} m): not the same row"
            )
    steps = [np.linalg.norm(np.diff(q, axis=0), axis=1) for q in xy if len(q) > 1]
    join = 1.5 * float(np.median(np.concatenate(steps))) if steps else 0.0
    stretches = covered_stretches(spans, join)
    for (_, end), (start, _) in itertools.pairwise(stretches):
        if start - end > p.max_dataset_gap_m:
            raise StalkbotError(
                f"the datasets leave {start - end:.2f} m of the row uncovered at "
                f"{end:.2f} m along it (at most {p.max_dataset_gap_m:g} m): give the datasets "
                "of one row, without long stretches missing"
            )
    return origin, u, stretches


def windows(count: int, window: int, stride: int) -> list[tuple[int, int]]:
    """(start, stop) of the stitched clouds of ``count`` frames; the last one ends at the last
    frame, so no frame is left out."""
    w = min(window, count)
    starts = list(range(0, count - w + 1, stride))
    if starts[-1] + w < count:
        starts.append(count - w)
    return [(s, s + w) for s in starts]


def window_stalks(
    frames: Sequence[TwinFrame], params: Any, stitch: str, cancel: CancelToken | None = None
) -> list[Stalk]:
    """Pipeline B on ``frames`` stitched (in the first frame's sensor frame), world frame out."""
    from pipeline.cloud import PointCloud
    from pipeline.stalks.detect import detect_stalks

    clouds = [f.cloud() for f in frames]
    pose0 = frames[0].pose
    if stitch == "icp" and len(frames) > 1:
        from pipeline.frontend.stitch import stitch_clouds

        odo = np.stack([f.odometry if f.odometry is not None else f.pose for f in frames])
        cloud = stitch_clouds(clouds, odometry=odo, cancel=cancel).cloud
    else:
        inv0 = np.linalg.inv(pose0)
        cloud = PointCloud.concatenate([c.transformed(inv0 @ f.pose) for c, f in
                                        zip(clouds, frames, strict=True)])  # fmt: skip
    up = pose0[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    res = detect_stalks(cloud, params, up=up, cancel=cancel)
    r, t = pose0[:3, :3], pose0[:3, 3]

    def world(v: tuple[float, float, float]) -> tuple[float, float, float]:
        q = r @ np.asarray(v) + t
        return (float(q[0]), float(q[1]), float(q[2]))

    return [s.model_copy(update={"base": world(s.base), "top": world(s.top)}) for s in res.stalks]


def row_map(
    datasets: Sequence[TwinDataset],
    params: RowMapParams | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> RowMap:
    """The stalk map of a row from its datasets, in order along it (module docstring).

    A stitched cloud pipeline B fails on (too few points, no ground) is left out with a
    warning; if every one fails, or no stalk of the imaged row is found, that is an error."""
    p = params or RowMapParams()
    origin, u, covered = dataset_spans(datasets, p)
    stalk_params = PARAMETER_SETS[p.stalk_set or DEFAULT_SET]()
    todo = [(d, a, b) for d, ds in enumerate(datasets)
            for a, b in windows(len(ds.frames), p.window, p.stride)]  # fmt: skip
    clouds: list[tuple[float, list[Stalk]]] = []
    warnings: list[str] = []
    for k, (d, a, b) in enumerate(todo):
        check(cancel)
        report(progress, k / len(todo), f"cloud {k + 1} of {len(todo)}")
        frames = datasets[d].frames[a:b]
        try:
            found = window_stalks(frames, stalk_params, p.stitch, cancel)
        except Cancelled:
            raise
        except StalkbotError as exc:
            warnings.append(f"{datasets[d].root} frames {a}-{b - 1}: {exc}")
            continue
        mid = np.mean([f.pose[:2, 3] for f in frames], axis=0)
        clouds.append((float((mid - origin) @ u), found))
    if not clouds:
        raise StalkbotError(f"pipeline B failed on every stitched cloud: {warnings[0]}")
    report(progress, 0.99, "tracking")
    clouds.sort(key=lambda c: c[0])  # tracking takes clouds in driving order
    tracks = track_stalks([c[1] for c in clouds], p.track)
    m = map_from_tracks(tracks, covered, origin, u, p)
    if m.count == 0:
        raise StalkbotError(
            f"no stalks found along the {m.length_m:.2f} m of row the datasets cover "
            f"({sum(len(c[1]) for c in clouds)} detections in {len(clouds)} clouds)"
        )
    report(progress, 1.0, "done")
    return m.model_copy(update={
        "datasets": len(datasets), "frames": sum(len(ds.frames) for ds in datasets),
        "clouds": len(clouds), "detections": sum(len(c[1]) for c in clouds),
        "warnings": warnings,
    })  # fmt: skip


# -- the table (the plot is in rowmap_plot.py) ------------------------------------------------

CSV_COLUMNS = ("id", "along_m", "lateral_m", "x_m", "y_m", "diameter_mm", "seen_height_m",
               "observations", "spacing_m")  # fmt: skip


def csv_text(m: RowMap) -> str:
    """The per-stalk table as CSV text (metres to 0.1 mm, diameters to 0.01 mm)."""

    def cell(v: Any, digits: int) -> Any:
        return "" if v is None else (round(v, digits) if isinstance(v, float) else v)

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for s in m.stalks:
        w.writerow([cell(getattr(s, c), 2 if c == "diameter_mm" else 4) for c in CSV_COLUMNS])
    return buf.getvalue()


def write_csv(m: RowMap, path: Path | str) -> Path:
    """The per-stalk table written as CSV, atomically."""
    with atomic_write(path, "w") as f:
        f.write(csv_text(m))  # type: ignore[arg-type]
    return Path(path)
