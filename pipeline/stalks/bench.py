"""Benchmark of pipeline B on the digital twin: discrete and continuous scores (thesis 6.2).

Discrete (6.2.1): each twin flash scene is 5 frames; their clouds are stitched into one (ICP from
odometry, :func:`pipeline.frontend.stitch.stitch_clouds`, or placed by the true poses), pipeline B
runs on it, and its stalks, mapped to the world with the first frame's true pose, are matched to the
scene's truth (:func:`pipeline.evaluate.match_stalks`). Counts add up over scenes.

Continuous (6.2.2): along a twin row of many frames, a stitched cloud is made from every
``window`` consecutive frames, every ``stride`` frames (the thesis: 378 clouds from 916 images,
about 2.4 new frames per cloud). Every cloud's stalks go to the world frame and are tracked
(:mod:`pipeline.stalks.tracking`); the tracks are scored once against the row's truth, and make the
row's stalk map.

Which stalks count. The twin's truth lists the stalks of both rows it grows: row 0, the row the
camera images from 0.5 m, and row 1, 0.76 m behind it, which the twin calls background clutter
but whose stalks often show with thousands of points. The robot counts and grasps the row it
drives along, so by default (``rows="imaged"``) far-row stalks are optional: finding one is not
a false positive, missing one not a false negative. ``rows="all"`` scores every row.

Datasets are generated on first use into a cache directory and reused after.

Run as ``stalkbot bench stalks --cache DIR`` with ``--scenes 20 --first-seed 100
--row-length 0`` for the held-out scenes, ``--first-seed 0`` for the training ones, ``--scenes 0
--row-length 20 [--stitch poses]`` for the row; ``--record`` keeps a run's figures in
BENCHMARKS.md.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.evaluate import Scores, Truth, match_stalks
from pipeline.frontend.stitch import stitch_clouds
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.results import Stalk
from pipeline.stalks.detect import detect_stalks
from pipeline.stalks.params import PARAMETER_SETS, StalkParams, TrackParams
from pipeline.stalks.tracking import StalkMap, stalk_map, track_stalks, tracked_stalks
from pipeline.twin.cameras import PROFILES
from pipeline.twin.dataset import TwinDataset, TwinFrame, load_dataset
from pipeline.twin.generate import generate_dataset

Stitching = Literal["icp", "poses"]
Rows = Literal["imaged", "all"]


class StalkBenchParams(BaseModel):
    """What ``bench stalks`` runs: ``scenes`` held-out twin flash scenes (5-frame stitched
    clouds at image ``scale``) from ``first_seed`` on (tuning used 0-19, so 100 and up are held
    out) and ``train_scenes`` training ones from ``train_seed`` on, of each twin variant in
    ``variants`` (:mod:`pipeline.twin.variants`), each (variant, split) scored on its own; the
    baseline's held-out scenes also thinned at random to ``thin_points`` (0: not); and a twin row of
    ``row_length_m`` (0: none) from ``row_seed`` at ``row_scale``, stitched every ``stride``
    frames over ``window`` frames and scored continuously. ``sets`` are the parameter sets of
    :data:`pipeline.stalks.detect.PARAMETER_SETS` to run; ``stitch`` and ``rows`` as in
    :func:`evaluate_discrete`."""

    model_config = ConfigDict(extra="forbid")

    scenes: int = Field(20, ge=0)
    first_seed: int = Field(100, ge=0)
    train_scenes: int = Field(10, ge=0)
    train_seed: int = Field(0, ge=0)
    variants: list[str] = Field(default_factory=lambda: ["baseline", "mixed"])
    scale: float = Field(0.5, gt=0.0, le=1.0)
    row_length_m: float = Field(20.0, ge=0.0)
    row_seed: int = Field(200, ge=0)
    row_scale: float = Field(0.25, gt=0.0, le=1.0)
    sets: list[str] = Field(default_factory=lambda: ["published", "default"])
    stitch: Stitching = "icp"
    rows: Rows = "imaged"
    window: int = Field(5, ge=1)
    stride: int = Field(2, ge=1)
    thin_points: int = Field(800_000, ge=0)

    @model_validator(mode="after")
    def _known_sets(self) -> StalkBenchParams:
        from pipeline.twin.variants import known_variant

        for name in self.sets:
            if name not in PARAMETER_SETS:
                raise ValueError(f"unknown parameter set {name!r}; choose from "
                                 f"{', '.join(PARAMETER_SETS)}")  # fmt: skip
        for name in self.variants:
            known_variant(name)
        return self

    def groups(self) -> list[tuple[str, str, list[int]]]:
        """(variant, split, seeds) of every group of scenes the benchmark scores."""
        from pipeline.twin.variants import variant_splits

        return variant_splits(
            self.variants, self.train_seed, self.train_scenes, self.first_seed, self.scenes
        )


def scored_truth(truth: Truth, rows: Rows = "imaged") -> Truth:
    """``truth`` with the stalks outside the imaged row made optional (module docstring)."""
    if rows == "all":
        return truth
    stalks = [
        s if getattr(s, "row", 0) == 0 else s.model_copy(update={"visible_points": 0})
        for s in truth.stalks
    ]
    return truth.model_copy(update={"stalks": stalks})


def scene_dataset(
    cache: Path, seed: int, *, frames: int = 5, row_length_m: float | None = None,
    scale: float = 0.5, variant: str = "baseline",
) -> TwinDataset:  # fmt: skip
    """The twin flash dataset for these settings (``variant`` of :mod:`pipeline.twin.variants`,
    by default today's field without the hard cases), generated into ``cache`` if not there
    yet."""
    from pipeline.twin.variants import variant_params

    row = "" if row_length_m is None else f"_row{row_length_m:g}m"
    tag = "" if variant == "baseline" else f"_{variant}"
    out = Path(cache) / f"flash_seed{seed}_frames{frames}{row}_scale{scale:g}{tag}"
    if (out / "manifest.json").is_file():
        return load_dataset(out)
    return generate_dataset(out, "flash", seed, frames=frames, row_length_m=row_length_m,
                            scale=scale, stereo=False, params=variant_params(variant))  # fmt: skip


def row_dataset(cache: Path, seed: int, length_m: float, *, scale: float = 0.5) -> TwinDataset:
    """A twin flash row ``length_m`` long with as many frames (one every ``step_m``) as fit."""
    prof = PROFILES["flash"]
    margin = 2.0 * (prof.view_half_width(prof.distance_m) + 0.05)
    frames = math.floor((length_m - margin) / prof.step_m + 1e-9) + 1
    if frames < 5:
        raise StalkbotError(f"a row of {length_m} m is too short; give at least 1.3 m")
    return scene_dataset(cache, seed, frames=frames, row_length_m=length_m, scale=scale)


def stitched_cloud(
    frames: Sequence[TwinFrame], stitching: Stitching = "icp"
) -> tuple[PointCloud, NDArray[np.float64], float]:
    """The frames' clouds stitched into the first camera's frame, that frame's true world pose,
    and the time stitching took (s)."""
    clouds = [f.cloud() for f in frames]
    t0 = time.perf_counter()
    if stitching == "icp":
        odo = [f.odometry if f.odometry is not None else f.pose for f in frames]
        cloud = stitch_clouds(clouds, odometry=np.stack(odo)).cloud
    else:
        inv0 = np.linalg.inv(frames[0].pose)
        cloud = PointCloud.concatenate([c.transformed(inv0 @ f.pose) for c, f in
                                        zip(clouds, frames, strict=True)])  # fmt: skip
    return cloud, frames[0].pose, time.perf_counter() - t0


def to_world(stalks: Sequence[Stalk], pose: NDArray[np.float64]) -> list[Stalk]:
    """``stalks`` mapped by the rigid 4x4 ``pose``."""

    def m(v: tuple[float, float, float]) -> tuple[float, float, float]:
        q = pose[:3, :3] @ np.asarray(v) + pose[:3, 3]
        return (float(q[0]), float(q[1]), float(q[2]))

    return [s.model_copy(update={"base": m(s.base), "top": m(s.top)}) for s in stalks]


@dataclass
class CloudRun:
    """One stitched cloud through pipeline B: world-frame stalks, points and stage times."""

    stalks: list[Stalk]
    points: int
    timings_s: dict[str, float]


def thinned(cloud: PointCloud, points: int | None, seed: int = 0) -> PointCloud:
    """A uniform random subset of ``points`` of the cloud's points (all if it has fewer)."""
    if points is None or len(cloud) <= points:
        return cloud
    keep = np.random.default_rng(seed).choice(len(cloud), size=points, replace=False)
    return cloud.select(np.sort(keep))


def run_cloud(
    frames: Sequence[TwinFrame],
    params: StalkParams,
    stitching: Stitching,
    *,
    thin_points: int | None = None,
    seed: int = 0,
) -> CloudRun:
    """Stitch ``frames``, optionally thin the stitched cloud to ``thin_points`` at random
    (:func:`thinned`), detect (the camera's -y is the rough vertical), map to the world.

    The timings are the stages' wall times, ``detect`` their sum (levelling and normals
    included) and ``detect_cpu`` the process CPU time detection took (all threads: on a busy
    machine it is the steadier figure)."""
    cloud, pose, stitch_s = stitched_cloud(frames, stitching)
    cloud = thinned(cloud, thin_points, seed)
    cpu0 = time.process_time()
    res = detect_stalks(cloud, params, up=(0.0, -1.0, 0.0))
    cpu = time.process_time() - cpu0
    timings = {"stitch": stitch_s, **res.timings_s}
    timings["detect"] = sum(v for k, v in res.timings_s.items())
    timings["detect_cpu"] = cpu
    return CloudRun(to_world(res.stalks, pose), len(cloud), timings)


@dataclass
class DiscreteResult:
    scores: Scores
    per_scene: list[Scores]
    points: list[int]
    timings_s: list[dict[str, float]] = field(default_factory=list)

    def median_timings(self) -> dict[str, float]:
        return median_timings(self.timings_s)


def median_timings(runs: Sequence[dict[str, float]]) -> dict[str, float]:
    """Per-stage median over runs (stages missing from a run are left out of its median)."""
    keys = dict.fromkeys(k for r in runs for k in r)
    return {k: statistics.median(r[k] for r in runs if k in r) for k in keys}


def evaluate_discrete(
    datasets: Sequence[TwinDataset],
    params: StalkParams,
    stitching: Stitching = "icp",
    rows: Rows = "imaged",
    *,
    thin_points: int | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> DiscreteResult:
    """Pipeline B on each dataset's stitched cloud, scored against its truth (6.2.1).

    With ``thin_points``, each stitched cloud is first thinned to that many points at random
    (the issue's ~800k-point clouds; the twin's 5-frame clouds at scale 0.5 have ~2.6 M)."""
    per, pts, times = [], [], []
    for i, ds in enumerate(datasets):
        check(cancel)
        report(progress, i / max(1, len(datasets)), f"scene {i + 1} of {len(datasets)}")
        run = run_cloud(ds.frames, params, stitching, thin_points=thin_points, seed=i)
        per.append(match_stalks(run.stalks, scored_truth(ds.truth, rows)).scores)
        pts.append(run.points)
        times.append(run.timings_s)
    total = sum(per[1:], per[0]) if per else Scores.from_counts(0, 0, 0)
    return DiscreteResult(total, per, pts, times)


@dataclass
class ContinuousResult:
    scores: Scores
    clouds: int
    detections: int
    stalk_map: StalkMap
    truth_map: dict[str, float]
    timings_s: list[dict[str, float]]


def evaluate_row(
    dataset: TwinDataset,
    params: StalkParams,
    *,
    window: int = 5,
    stride: int = 2,
    stitching: Stitching = "icp",
    rows: Rows = "imaged",
    track: TrackParams | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> ContinuousResult:
    """Stalks tracked along a row of frames and scored once against its truth (6.2.2)."""
    frames = dataset.frames
    starts = list(range(0, max(1, len(frames) - window + 1), stride))
    per_cloud, times = [], []
    for k, s in enumerate(starts):
        check(cancel)
        report(progress, k / len(starts), f"cloud {k + 1} of {len(starts)}")
        run = run_cloud(frames[s : s + window], params, stitching)
        per_cloud.append(run.stalks)
        times.append(run.timings_s)
    tp = track or TrackParams()
    tracks = track_stalks(per_cloud, tp)
    scores = match_stalks(tracked_stalks(tracks, tp), scored_truth(dataset.truth, rows)).scores
    xs = [f.pose[0, 3] for f in frames]
    extent = (min(xs), max(xs))
    smap = stalk_map(tracks, extent_m=extent, row_halfwidth_m=ROW_HALFWIDTH_M, params=tp)
    return ContinuousResult(
        scores, len(starts), sum(map(len, per_cloud)), smap, truth_map(dataset.truth, extent), times
    )


ROW_HALFWIDTH_M = 0.25
"""Half-width of the imaged row for the stalk map: rows are 0.76 m apart (thesis 3.1)."""


def truth_map(truth: Truth, extent_m: tuple[float, float]) -> dict[str, float]:
    """The true count per metre and mean diameter of the imaged row's stalks (row 0) whose
    base lies within ``extent_m`` along x, to compare with the tracked stalk map."""
    lo, hi = extent_m
    row0 = [s for s in truth.stalks if getattr(s, "row", 0) == 0 and lo <= s.base[0] <= hi]
    length = hi - lo
    return {
        "count": float(len(row0)),
        "per_metre": len(row0) / length if length > 0 else 0.0,
        "mean_diameter_m": float(np.mean([2 * s.radius for s in row0])) if row0 else 0.0,
    }


def stalk_bench(
    params: StalkBenchParams,
    cache: Path,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, dict[str, Any]]:
    """Per parameter set: ``discrete VARIANT/SPLIT`` scores of each group of scenes (and
    ``discrete_thinned``, the baseline's held-out ones thinned) with the scenes' median points
    and stage times, and ``continuous`` scores with the row's stalk map and its
    truth; datasets are generated into ``cache`` on first use and reused after."""
    from pipeline.stalks.params import PARAMETER_SETS

    report(progress, 0.0, "twin datasets")
    groups = {f"{v}/{split}": [scene_dataset(cache, s, scale=params.scale, variant=v)
                               for s in seeds]
              for v, split, seeds in params.groups()}  # fmt: skip
    row = None
    if params.row_length_m > 0:
        row = row_dataset(cache, params.row_seed, params.row_length_m, scale=params.row_scale)
    figures: dict[str, dict[str, Any]] = {}
    for k, name in enumerate(params.sets):
        report(progress, k / len(params.sets), f"parameter set {name}")
        p = PARAMETER_SETS[name]()
        out: dict[str, Any] = {}
        runs = [(f"discrete {g}", ds, None) for g, ds in groups.items()]
        if params.thin_points and "baseline/held_out" in groups:
            runs.append(("discrete_thinned", groups["baseline/held_out"], params.thin_points))
        for key, datasets, points in runs:
            d = evaluate_discrete(datasets, p, params.stitch, params.rows, thin_points=points,
                                  cancel=cancel)  # fmt: skip
            out[key] = {**d.scores.model_dump(), "scenes": len(datasets),
                        "thin_points": points, "median_points": statistics.median(d.points),
                        "median_times_s": d.median_timings()}  # fmt: skip
        if row is not None:
            c = evaluate_row(row, p, window=params.window, stride=params.stride,
                             stitching=params.stitch, rows=params.rows, cancel=cancel)  # fmt: skip
            out["continuous"] = {**c.scores.model_dump(), "clouds": c.clouds,
                                 "detections": c.detections, "row_length_m": params.row_length_m,
                                 "stalk_map": c.stalk_map.model_dump(exclude={"stalks"}),
                                 "truth_map": c.truth_map,
                                 "median_times_s": median_timings(c.timings_s)}  # fmt: skip
        figures[name] = out
    report(progress, 1.0, "done")
    return figures
