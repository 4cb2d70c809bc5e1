"""Benchmark of pipeline C on twin s7 (mast camera) scenes: precision, coverage, stage times.

Each scene: ``frames`` frames (truth-depth clouds with the twin's stereo noise, no SGBM), stitched
from their drifting odometry, grasp points pruned by a reachability test (the arm's IK with the
robot at the last frame: the caller passes it, e.g. :func:`hardware.reach.arm_reachability`, so this
library module needs no hardware). Precision: the share of grasp points within a true stalk's radius
+ 15 mm of its axis. Coverage: the share of the reachable, visible stalks (at least the truth's
``min_visible_points`` labelled points inside the reach, placed by the true poses) with a correct
grasp point. Times are wall-clock stage medians, and CPU seconds.

Splits (issue 16): the thesis tuned on the scenes it measured; here the ``tuned`` set was chosen
on training seeds 1-22 and the benchmark's held-out seeds start at 1000. Each split is run on
each twin variant (:mod:`pipeline.twin.variants`: today's field ``baseline``, the hard cases
``leaves``, ``clumps``, ``stretches`` one at a time, and ``mixed``, the default mix of all
three), and every (variant, split) is reported on its own.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline.evaluate import score_grasp_points
from pipeline.grasp.detect import detect_grasp_points_in_frames
from pipeline.grasp.params import GraspParams, Reachability
from pipeline.twin.labels import STALK_BASE


class GraspBenchParams(BaseModel):
    """``scenes`` held-out twin s7 datasets from ``seed`` on (tuning used 1-22, so 1000 and up
    are held out) and ``train_scenes`` training ones from ``train_seed`` on, of each twin
    variant in ``variants``, ``frames`` each, at image ``scale`` (1: the S7's full
    resolution)."""

    model_config = ConfigDict(extra="forbid")

    scenes: int = Field(30, ge=0)
    seed: int = Field(1000, ge=0)
    train_scenes: int = Field(10, ge=0)
    train_seed: int = Field(1, ge=0)
    variants: list[str] = Field(default_factory=lambda: ["baseline", "mixed"])
    frames: int = Field(5, ge=2)
    scale: float = Field(0.5, gt=0.0, le=1.0)

    @field_validator("variants")
    @classmethod
    def _known(cls, v: list[str]) -> list[str]:
        from pipeline.twin.variants import known_variant

        return [known_variant(name) for name in v]

    def runs(self) -> list[tuple[str, str, list[int]]]:
        """(variant, split, seeds) of every group the benchmark reports."""
        from pipeline.twin.variants import variant_splits

        return variant_splits(
            self.variants, self.train_seed, self.train_scenes, self.seed, self.scenes
        )


def reachable_visible_stalks(
    xyz: np.ndarray, labels: np.ndarray, reachable: Reachability, min_points: int
) -> set[int]:
    """Truth ids of the stalks with at least ``min_points`` labelled points the arm reaches."""
    stalk = labels >= STALK_BASE
    ok = stalk & reachable(xyz) if stalk.any() else stalk
    ids, counts = np.unique(labels[ok] - STALK_BASE, return_counts=True)
    return {int(i) for i in ids[counts >= min_points]}


def scene_rows(
    bench: GraspBenchParams,
    params: GraspParams,
    reachable: Reachability,
    cache: Path,
    variant: str = "baseline",
    seeds: Sequence[int] | None = None,
) -> Iterator[dict[str, Any]]:
    """One row per scene of twin ``variant`` (``seeds``, default the held-out ones): seed,
    points, grasp points, wrong ones, reachable visible stalks, covered ones, CPU seconds, the
    stage times (``timings_s``) and the pairs placed by odometry only (``odometry_pairs``).
    Datasets are generated into ``cache`` and reused from it."""
    from pipeline.twin import generate_dataset, load_dataset
    from pipeline.twin.variants import variant_params

    for s in range(bench.seed, bench.seed + bench.scenes) if seeds is None else seeds:
        tag = "" if variant == "baseline" else f"{variant}-"
        path = cache / f"s7-{tag}{s}-f{bench.frames}-x{bench.scale:g}"
        if not (path / "manifest.json").exists():
            generate_dataset(path, "s7", s, frames=bench.frames, scale=bench.scale,
                             stereo=False, params=variant_params(variant))  # fmt: skip
        ds = load_dataset(path)
        clouds = [f.cloud() for f in ds.frames]
        odo = np.stack([f.odometry for f in ds.frames])  # type: ignore[arg-type]
        cpu0 = time.process_time()
        result = detect_grasp_points_in_frames(
            clouds, odo, params, reachable=reachable, reach_frame=-1
        )
        cpu = time.process_time() - cpu0
        notes = result.model_extra.get("stitch_notes") or []
        truth = ds.truth.transformed(np.linalg.inv(ds.frames[0].pose), frame="camera0")
        ev = score_grasp_points(result.grasp_points, truth)
        # Which stalks the arm could grip: labelled points placed by the true poses, in the
        # robot's (last) camera frame.
        last = np.linalg.inv(ds.frames[-1].pose)
        xyz = np.concatenate(
            [c.transformed(last @ f.pose).xyz for c, f in zip(clouds, ds.frames, strict=True)]
        )
        labels = np.concatenate([f.labels() for f in ds.frames])
        required = reachable_visible_stalks(xyz, labels, reachable, truth.min_visible_points)
        covered = {i for i in ev.per_point_truth_ids if i is not None} & required
        yield {
            "variant": variant,
            "seed": s,
            "points": sum(len(c) for c in clouds),
            "grasp_points": len(ev.per_point_truth_ids),
            "wrong": ev.wrong,
            "required": len(required),
            "covered": len(covered),
            "cpu_s": cpu,
            "timings_s": result.timings_s,
            "odometry_pairs": len(notes),
        }


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals, precision, coverage and median times over the benchmark's scenes."""
    total = sum(r["grasp_points"] for r in rows)
    wrong = sum(r["wrong"] for r in rows)
    required = sum(r["required"] for r in rows)
    covered = sum(r["covered"] for r in rows)
    timings = [r["timings_s"] for r in rows]
    stages = list(dict.fromkeys(k for t in timings for k in t))
    return {
        "scenes": len(rows),
        "median_points_per_scene": statistics.median(r["points"] for r in rows),
        "grasp_points": total,
        "wrong": wrong,
        "precision": (total - wrong) / total if total else 1.0,
        "reachable_visible_stalks": required,
        "covered_stalks": covered,
        "coverage": covered / required if required else 1.0,
        "median_wall_s": {
            k: round(statistics.median(t.get(k, 0.0) for t in timings), 4) for k in stages
        },
        "median_cpu_s": round(statistics.median(r["cpu_s"] for r in rows), 4),
    }
