"""Benchmark of the front end: each stage timed on twin data and on the real Aloe pair.

Stages: SGBM on the Aloe pair's 1.1 MP top with its accuracy against the pair's ground truth
(several matcher settings side by side) and on a twin flash frame; statistical outlier removal
plus normals on 300k points; levelling of a flash frame (and optionally of many, one per seed,
with the tilt left in the twin's soil); stitching of five s7 frames with and without odometry,
with the worst pair's error against the true poses; optionally stitching on S7 scenes with
real-stereo noise and rough odometry, against the true poses and the odometry. Every figure
is a median over ``runs`` calls, wall-clock and process CPU seconds (CPU time is the fairer
figure when other jobs share the cores: wall time then inflates).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cloud import PointCloud
from pipeline.frontend.filters import remove_statistical_outliers
from pipeline.frontend.level import LevelResult, level_ground, surface_tilt_rad
from pipeline.frontend.normals import estimate_normals
from pipeline.frontend.params import SgbmParams
from pipeline.frontend.stereo import compute_disparity, read_image
from pipeline.frontend.stitch import stitch_clouds


class FrontendBenchParams(BaseModel):
    """What ``bench frontend`` runs: ``runs`` per stage (the median is reported), the twin
    ``seed``, and ``level_frames`` more flash frames to level from ``level_seed`` on (levelling
    was tuned on seeds 0-23, so 100 and up are held out); ``noisy_scenes`` five-frame S7
    scenes with what real stereo carries and rough odometry, stitched with default parameters
    from ``noisy_seed`` on."""

    model_config = ConfigDict(extra="forbid")

    runs: int = Field(5, ge=1)
    seed: int = Field(0, ge=0)
    level_frames: int = Field(0, ge=0)
    level_seed: int = Field(100, ge=0)
    noisy_scenes: int = Field(0, ge=0, description="S7 scenes with real-stereo noise to stitch")
    noisy_seed: int = Field(2000, ge=0, description="seed of the first (the tests use 4)")


@dataclass
class StageFigure:
    """One benchmark row: median wall and CPU seconds of a stage, and what it achieved."""

    stage: str
    wall_s: float
    cpu_s: float
    note: str


def median_time(fn: Callable[[], object], runs: int) -> tuple[float, float, object]:
    """Median wall-clock and process CPU seconds of ``runs`` calls, and the last result."""
    wall, cpu, out = [], [], None
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu)), out


def aloe_figures(aloe_dir: Path, runs: int) -> list[StageFigure]:
    """SGBM settings side by side on the Aloe pair in ``aloe_dir`` (time on its 1.1 MP top,
    accuracy on the whole pair against ``aloeGT.png``); one skipped row if it is absent."""
    if not (aloe_dir / "aloeGT.png").is_file():
        return [
            StageFigure("aloe pair", float("nan"), float("nan"), f"skipped: {aloe_dir} not found")
        ]
    import cv2

    left, right = read_image(aloe_dir / "aloeL.jpg"), read_image(aloe_dir / "aloeR.jpg")
    gt = cv2.imread(str(aloe_dir / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    rows = []
    # The 1282x858 top of the pair is the 1.1 MP case.
    l11, r11 = left[:858], right[:858]
    for name, params in (
        ("default (3way, 256/5)", SgbmParams()),
        ("with LR check", SgbmParams(lr_check=True)),
        ("colour matching", SgbmParams(match_colour=True)),
        ("downsample 2", SgbmParams(downsample=2)),
        ("downsample 2, LR check", SgbmParams(downsample=2, lr_check=True)),
        ("plain HH 256/5 (colour)", SgbmParams(mode="hh", pad_left=False, match_colour=True)),
    ):
        wall, cpu, _ = median_time(lambda p=params: compute_disparity(l11, r11, p), runs)
        disp = compute_disparity(left, right, params)
        known = gt > 0
        valid = known & np.isfinite(disp)
        err = np.abs(disp[valid] - gt[valid])
        note = (
            f"aloe coverage {100 * valid.sum() / known.sum():.1f} %, >2 px "
            f"{100 * (err > 2).mean():.1f} %, median error {np.median(err):.2f} px"
        )
        rows.append(StageFigure(f"SGBM {name}, 1.1 MP", wall, cpu, note))
    return rows


def levelling_figures(tmp: Path, frames: int, first_seed: int) -> StageFigure:
    """Levelling over ``frames`` twin flash frames (one per seed): median time, tilt left."""
    from pipeline.twin import generate_dataset
    from pipeline.twin.labels import GROUND

    tilts, walls, cpus = [], [], []
    for seed in range(first_seed, first_seed + frames):
        ds = generate_dataset(
            tmp / f"level{seed}", "flash", seed, frames=1, scale=0.35, stereo=False
        )
        frame = ds.frames[0]
        cloud, ground = frame.cloud(), frame.labels() == GROUND
        wall, cpu, res = median_time(lambda c=cloud: level_ground(c), 1)
        walls.append(wall)
        cpus.append(cpu)
        tilts.append(np.degrees(surface_tilt_rad(res.cloud.xyz[ground])))  # type: ignore[attr-defined]
    t = np.array(tilts)
    note = (
        f"soil tilt left median {np.median(t):.2f}, worst {t.max():.2f} deg; "
        f"{int((t < 0.5).sum())} of {len(t)} under 0.5 deg"
    )
    last = first_seed + frames - 1
    name = f"levelling, {frames} flash frames (seeds {first_seed}-{last})"
    return StageFigure(name, float(np.median(walls)), float(np.median(cpus)), note)


def _subset(cloud: PointCloud, points: int, rng: np.random.Generator) -> PointCloud:
    return cloud.select(np.sort(rng.choice(len(cloud), min(points, len(cloud)), False)))


def tilt_note(res: LevelResult, ground: NDArray[np.bool_]) -> str:
    """The tilt left in the twin's soil (``ground`` marks its points) after levelling."""
    if ground.sum() < 3:
        return "no ground points to check"
    tilt = np.degrees(surface_tilt_rad(res.cloud.xyz[ground]))
    return f"tilt left in the twin's soil (area-weighted plane) {tilt:.2f} deg"


def worst_pair_error(est: NDArray[np.float64], truth: NDArray[np.float64]) -> tuple[float, float]:
    """The worst consecutive-pair error of poses ``est`` against ``truth``: (metres, radians)."""
    worst_t, worst_r = 0.0, 0.0
    for i in range(1, len(truth)):
        d = np.linalg.inv(np.linalg.inv(truth[i - 1]) @ truth[i]) @ (
            np.linalg.inv(est[i - 1]) @ est[i]
        )
        worst_t = max(worst_t, float(np.linalg.norm(d[:3, 3])))
        worst_r = max(worst_r, float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    return worst_t, worst_r


def _relative_errors(
    est: NDArray[np.float64], truth: NDArray[np.float64], i: int, j: int
) -> tuple[float, float]:
    """Error of frame ``j`` relative to frame ``i`` in ``est`` against ``truth``: (mm, deg)."""
    d = np.linalg.inv(np.linalg.inv(truth[i]) @ truth[j]) @ (np.linalg.inv(est[i]) @ est[j])
    angle = np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))
    return 1000 * float(np.linalg.norm(d[:3, 3])), float(np.degrees(angle))


def noisy_stitch_figures(tmp: Path, scenes: int, first_seed: int) -> StageFigure:
    """Stitching on ``scenes`` five-frame S7 scenes with real-stereo noise (0.35 px, 2 %
    mismatches, dark background) and rough odometry, default parameters: the consecutive
    pairs' and the fifth frame's errors against the true poses, next to the odometry's."""
    from pipeline.twin import generate_dataset
    from pipeline.twin.params import NoiseParams, OdometryParams, TwinParams

    twin = TwinParams(noise=NoiseParams.real_stereo(), odometry=OdometryParams.rough())
    pairs, fifth, odo_fifth, kept, wall, cpu = [], [], [], 0, 0.0, 0.0
    for seed in range(first_seed, first_seed + scenes):
        ds = generate_dataset(tmp / f"s7-noisy-{seed}", "s7", seed, frames=5, scale=0.5,
                              stereo=False, params=twin)  # fmt: skip
        clouds = [f.cloud() for f in ds.frames]
        odo = np.array([f.odometry for f in ds.frames])
        truth = np.array([f.pose for f in ds.frames])
        w, c = time.perf_counter(), time.process_time()
        res = stitch_clouds(clouds, odo)
        wall, cpu = wall + time.perf_counter() - w, cpu + time.process_time() - c
        est = res.pose_arrays()
        kept += sum(not p.accepted for p in res.pairs)
        pairs += [_relative_errors(est, truth, i - 1, i) for i in range(1, len(truth))]
        fifth.append(_relative_errors(est, truth, 0, len(truth) - 1))
        odo_fifth.append(_relative_errors(odo, truth, 0, len(truth) - 1))
    pe, fe, oe = np.array(pairs), np.array(fifth), np.array(odo_fifth)
    note = (
        f"pairs median {np.median(pe[:, 0]):.2f} mm / {np.median(pe[:, 1]):.3f} deg, max "
        f"{pe[:, 0].max():.2f} mm / {pe[:, 1].max():.3f} deg; frame 5 against 1 max "
        f"{fe[:, 0].max():.2f} mm / {fe[:, 1].max():.3f} deg (odometry alone max "
        f"{oe[:, 0].max():.1f} mm / {oe[:, 1].max():.2f} deg); {kept} pairs kept their start"
    )
    name = f"stitch real-stereo noise, {scenes} S7 scenes x 5 frames (per scene)"
    return StageFigure(name, wall / scenes, cpu / scenes, note)


def frontend_bench(params: FrontendBenchParams, aloe_dir: Path) -> list[StageFigure]:
    """Every stage's figures (module docstring), on twin data in a temporary directory."""
    from pipeline.twin import generate_dataset
    from pipeline.twin.cameras import PROFILES
    from pipeline.twin.generate import stereo_matcher_params
    from pipeline.twin.labels import GROUND

    runs = params.runs
    rows = aloe_figures(aloe_dir, runs)
    rng = np.random.default_rng(params.seed)
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-") as tmp:
        flash = generate_dataset(
            Path(tmp) / "flash", "flash", params.seed, frames=1, scale=0.35, stereo=False
        )
        frame = flash.frames[0]
        left, right = frame.left_image(), frame.right_image()
        # The twin's search range for this camera, with our default matcher settings.
        rng_d = stereo_matcher_params(PROFILES["flash"], float(flash.calibration.K[0, 0]))
        sgbm = SgbmParams(min_disparity=rng_d.min_disparity, num_disparities=rng_d.num_disparities)
        wall, cpu, disp = median_time(lambda: compute_disparity(left, right, sgbm), runs)
        mp = left.shape[0] * left.shape[1] / 1e6
        valid = f"{100 * np.isfinite(disp).mean():.0f} % valid"  # type: ignore[call-overload]
        rows.append(StageFigure(f"SGBM default, twin flash {mp:.2f} MP", wall, cpu, valid))
        cloud = frame.cloud()
        sub = _subset(cloud, 300_000, rng)

        def sor_normals() -> int:
            kept, _ = remove_statistical_outliers(sub)
            return len(estimate_normals(kept))

        wall, cpu, kept = median_time(sor_normals, runs)
        rows.append(StageFigure("SOR (k 10, 1 std) + normals (10 mm)", wall, cpu,
                                f"{len(sub)} -> {kept} points"))  # fmt: skip
        wall, cpu, res = median_time(lambda: level_ground(cloud), runs)
        note = tilt_note(res, frame.labels() == GROUND)  # type: ignore[arg-type]
        rows.append(StageFigure("levelling (flash frame)", wall, cpu, note))
        if params.level_frames:
            rows.append(levelling_figures(Path(tmp), params.level_frames, params.level_seed))

        s7 = generate_dataset(
            Path(tmp) / "s7", "s7", params.seed, frames=5, scale=0.5, stereo=False
        )
        clouds = [_subset(f.cloud(), 200_000, rng) for f in s7.frames]
        odo = np.array([f.odometry for f in s7.frames])
        truth = np.array([f.pose for f in s7.frames])
        stitch_clouds(clouds[:2], odo[:2])  # warm-up: Open3D's first call pays set-up costs
        for name, o in (("with odometry", odo), ("from identity", None)):
            wall, cpu, st = median_time(lambda o=o: stitch_clouds(clouds, o), runs)
            err_m, err_rad = worst_pair_error(st.pose_arrays(), truth)  # type: ignore[attr-defined]
            note = f"worst pair error {1000 * err_m:.1f} mm, {np.degrees(err_rad):.2f} deg"
            rows.append(
                StageFigure(f"stitch 5 x {len(clouds[0]) // 1000}k, {name}", wall, cpu, note)
            )
        if params.noisy_scenes:
            rows.append(noisy_stitch_figures(Path(tmp), params.noisy_scenes, params.noisy_seed))
    return rows
