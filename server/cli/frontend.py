"""Front-end commands: ``calibrate``, ``stereo disparity``, ``stereo cloud``, ``stitch``,
``level`` (thin wrappers over ``pipeline``), and the ``bench frontend`` benchmark."""

from __future__ import annotations

import glob
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from pipeline.cloud import atomic_write, parse_vector, read_cloud, write_cloud
from pipeline.errors import StalkbotError
from pipeline.frontend.calibration import (
    CalibrationParams,
    calibrate_stereo,
    check_image_size,
    load_calibration,
    rectify_pair,
)
from pipeline.frontend.level import LevelParams, level_ground, surface_tilt_rad
from pipeline.frontend.stereo import SgbmParams, compute_disparity, disparity_to_cloud, read_image
from pipeline.frontend.stitch import StitchParams, read_poses, stitch_clouds, write_poses
from server.cli.app import app, bench_app, fail, stereo_app


def _board(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        fail(f"--board must be COLSxROWS inner corners like 9x6, got {text!r}")
    return int(parts[0]), int(parts[1])


def _glob(pattern: str, side: str) -> list[str]:
    files = sorted(glob.glob(pattern))
    if not files:
        fail(f"--{side} {pattern!r} matches no files")
    return files


@app.command("calibrate")
def calibrate(
    left: Annotated[str, typer.Option(help="glob of the left chessboard images, e.g. 'L*.jpg'")],
    right: Annotated[str, typer.Option(help="glob of the right images (same sort order)")],
    out: Annotated[Path, typer.Option(help="calibration JSON to write")],
    board: Annotated[str, typer.Option(help="inner corners COLSxROWS")] = "9x6",
    square: Annotated[float, typer.Option(help="chessboard square side, metres")] = 0.025,
) -> None:
    """Calibrate a stereo pair from chessboard images; print RMS and rejected pairs."""
    if not square > 0:
        fail(f"--square must be a positive length in metres, got {square}")
    params = CalibrationParams(board=_board(board), square_m=square)
    rep = calibrate_stereo(_glob(left, "left"), _glob(right, "right"), params)
    rep.calibration.write(out)
    c = rep.calibration
    used = len(rep.pairs) - len(rep.rejected)
    print(f"RMS reprojection error: {c.rms_px:.3f} px over {used} of {len(rep.pairs)} pairs")
    print(f"baseline: {c.baseline_m:.4f} m; image size {c.image_size[0]}x{c.image_size[1]}")
    for p in rep.rejected:
        print(f"rejected: {Path(p.left).name} / {Path(p.right).name}: {p.reason}")
    print(f"wrote {out}")


def _sgbm_params(
    num_disparities: int, block_size: int, downsample: int, lr_check: bool
) -> SgbmParams:
    try:
        return SgbmParams(
            num_disparities=num_disparities,
            block_size=block_size,
            downsample=downsample,
            lr_check=lr_check,
        )
    except ValueError as exc:
        raise StalkbotError(f"bad stereo parameters: {exc.errors()[0]['msg']}") from exc  # type: ignore[attr-defined]


NumDisp = Annotated[int, typer.Option(help="disparity search range, full-resolution px")]
Block = Annotated[int, typer.Option(help="SGBM block size (odd)")]
Down = Annotated[int, typer.Option(help="shrink the images this many times before matching")]
LrCheck = Annotated[
    bool, typer.Option(help="also match right-to-left and drop inconsistent pixels (2.4x time)")
]


@stereo_app.command("disparity")
def disparity(
    left: Annotated[Path, typer.Argument(help="rectified left image")],
    right: Annotated[Path, typer.Argument(help="rectified right image")],
    out: Annotated[Path, typer.Option(help=".npy to write: float32 px of the left image, NaN")],
    num_disparities: NumDisp = 256,
    block_size: Block = 5,
    downsample: Down = 1,
    lr_check: LrCheck = False,
) -> None:
    """Disparity map of a rectified pair (StereoSGBM), saved as float32 .npy."""
    params = _sgbm_params(num_disparities, block_size, downsample, lr_check)
    disp = compute_disparity(read_image(left), read_image(right), params)
    with atomic_write(out) as f:
        np.save(f, disp)
    valid = float(np.isfinite(disp).mean())
    print(f"wrote {out}: {disp.shape[1]}x{disp.shape[0]}, {100 * valid:.1f} % valid")


@stereo_app.command("cloud")
def cloud(
    left: Annotated[Path, typer.Argument(help="left image from the calibrated camera")],
    right: Annotated[Path, typer.Argument(help="right image")],
    calib: Annotated[
        Path,
        typer.Option(
            help="stalkbot calibrate JSON, or a rectified camera's K/baseline_m/"
            "image_size JSON such as a twin manifest.json"
        ),
    ],
    out: Annotated[Path, typer.Option(help="cloud to write (.ply/.pcd/.npz)")],
    num_disparities: NumDisp = 256,
    block_size: Block = 5,
    downsample: Down = 1,
    lr_check: LrCheck = False,
    max_depth: Annotated[float | None, typer.Option(help="drop points farther, metres")] = None,
) -> None:
    """Rectify (unless the camera is already rectified), match and reproject to a cloud."""
    cal = load_calibration(calib)
    params = _sgbm_params(num_disparities, block_size, downsample, lr_check)
    li, ri = read_image(left), read_image(right)
    if li.shape != ri.shape:
        fail(
            f"{left} is {li.shape[1]}x{li.shape[0]} but {right} is {ri.shape[1]}x{ri.shape[0]}; "
            "a stereo pair has equal sizes"
        )
    check_image_size(li, cal, f"left ({left})")
    li, ri = rectify_pair(li, ri, cal)
    disp = compute_disparity(li, ri, params)
    pc = disparity_to_cloud(disp, li, cal.array("Q"), max_depth_m=max_depth)
    if len(pc) == 0:
        fail(f"no valid disparities in {left} / {right}; check the pair and --num-disparities")
    write_cloud(pc, out)
    print(f"wrote {out}: {len(pc)} points")


@app.command("stitch")
def stitch(
    frames: Annotated[list[Path], typer.Argument(help="clouds in camera frames, in order")],
    out: Annotated[Path, typer.Option(help="stitched cloud, in the first frame's camera frame")],
    odometry: Annotated[
        Path | None,
        typer.Option(help="JSON list of 4x4 row-major T_world_camera, one per frame"),
    ] = None,
    poses_out: Annotated[
        Path | None, typer.Option(help="write the refined T_world_camera list here")
    ] = None,
    min_fitness: Annotated[float, typer.Option(help="refuse a pair below this fitness")] = 0.3,
    max_rmse: Annotated[float, typer.Option(help="refuse a pair above this RMSE, m")] = 0.01,
) -> None:
    """Stitch clouds by chained point-to-plane ICP (from odometry or from identity)."""
    odo = None if odometry is None else read_poses(odometry)
    if odo is not None and len(odo) != len(frames):
        fail(f"{odometry} holds {len(odo)} poses but {len(frames)} frames were given")
    clouds = [read_cloud(f) for f in frames]
    params = StitchParams(min_fitness=min_fitness, max_rmse_m=max_rmse)
    res = stitch_clouds(clouds, odo, params)
    write_cloud(res.cloud, out)
    if poses_out is not None:
        write_poses(res.poses, poses_out)
    for p in res.pairs:
        print(f"{frames[p.index].name} -> {frames[p.index - 1].name}: fitness {p.fitness:.3f}, "
              f"RMSE {1000 * p.rmse_m:.2f} mm")  # fmt: skip
    print(f"wrote {out}: {len(res.cloud)} points")


@app.command("level")
def level(
    cloud_in: Annotated[Path, typer.Argument(metavar="IN", help="cloud to level")],
    out: Annotated[Path, typer.Option(help="levelled cloud: ground at z = 0, +z up")],
    transform_out: Annotated[
        Path | None, typer.Option(help="write the 4x4 row-major transform applied here")
    ] = None,
    up: Annotated[
        str,
        typer.Option(
            help="roughly which way is up in the input: x,y,z (default 0,-1,0, a "
            "camera frame; 0,0,1 for a world frame) or 'any'"
        ),
    ] = "0,-1,0",
) -> None:
    """Find the ground by RANSAC on brown points and rotate it to z = 0."""
    hint = None if up.strip().lower() == "any" else tuple(parse_vector(up, "--up"))
    if hint is not None and not np.linalg.norm(hint) > 0:
        fail(f"--up must be a non-zero vector or 'any', got {up!r}")
    res = level_ground(read_cloud(cloud_in), LevelParams(up_hint=hint))
    write_cloud(res.cloud, out)
    if transform_out is not None:
        with atomic_write(transform_out) as f:
            f.write(json.dumps(res.transform, indent=1).encode())
    src = "brown" if res.used_brown else "all (too few brown)"
    print(f"ground plane from {src} points: {res.inliers} inliers; wrote {out}")


def _median_time(fn: Callable[[], object], runs: int) -> tuple[tuple[float, float], object]:
    """Median wall-clock and process CPU seconds of ``runs`` calls, and the last result. CPU
    time is the fairer figure when other jobs share the cores (wall time then inflates)."""
    wall, cpu, out = [], [], None
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return (float(np.median(wall)), float(np.median(cpu))), out


def _aloe_figures(runs: int) -> list[tuple[str, tuple[float, float], str]]:
    aloe = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "stereo_aloe"
    if not (aloe / "aloeGT.png").is_file():
        return [("aloe pair", (float("nan"), float("nan")), f"skipped: {aloe} not found")]
    import cv2

    left, right = read_image(aloe / "aloeL.jpg"), read_image(aloe / "aloeR.jpg")
    gt = cv2.imread(str(aloe / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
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
        t, _ = _median_time(lambda p=params: compute_disparity(l11, r11, p), runs)
        disp = compute_disparity(left, right, params)
        known = gt > 0
        valid = known & np.isfinite(disp)
        err = np.abs(disp[valid] - gt[valid])
        rows.append((
            f"SGBM {name}, 1.1 MP", t,
            f"aloe coverage {100 * valid.sum() / known.sum():.1f} %, >2 px "
            f"{100 * (err > 2).mean():.1f} %, median error {np.median(err):.2f} px",
        ))  # fmt: skip
    return rows


def _levelling_figures(
    tmp: Path, frames: int, first_seed: int
) -> tuple[str, tuple[float, float], str]:
    """Levelling over ``frames`` twin flash frames (one per seed): median time, tilt left."""
    from pipeline.twin import generate_dataset
    from pipeline.twin.labels import GROUND

    tilts, walls, cpus = [], [], []
    for seed in range(first_seed, first_seed + frames):
        ds = generate_dataset(tmp / f"level{seed}", "flash", seed, frames=1, scale=0.35,
                              stereo=False)  # fmt: skip
        frame = ds.frames[0]
        cloud, ground = frame.cloud(), frame.labels() == GROUND
        (wall, cpu), res = _median_time(lambda c=cloud: level_ground(c), 1)
        walls.append(wall)
        cpus.append(cpu)
        tilts.append(np.degrees(surface_tilt_rad(res.cloud.xyz[ground])))  # type: ignore[attr-defined]
    t = np.array(tilts)
    note = (f"soil tilt left median {np.median(t):.2f}, worst {t.max():.2f} deg; "
            f"{int((t < 0.5).sum())} of {len(t)} under 0.5 deg")  # fmt: skip
    last = first_seed + frames - 1
    name = f"levelling, {frames} flash frames (seeds {first_seed}-{last})"
    return name, (float(np.median(walls)), float(np.median(cpus))), note


def run_frontend_bench(runs: int, seed: int, level_frames: int = 0, level_seed: int = 100) -> None:
    """The ``bench frontend`` body: twin data in a temporary directory, medians per stage."""
    from pipeline.frontend.filters import remove_statistical_outliers
    from pipeline.frontend.normals import estimate_normals
    from pipeline.twin import generate_dataset
    from pipeline.twin.cameras import PROFILES
    from pipeline.twin.generate import stereo_matcher_params

    rows = _aloe_figures(runs)
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-") as tmp:
        flash = generate_dataset(
            Path(tmp) / "flash", "flash", seed, frames=1, scale=0.35, stereo=False
        )
        frame = flash.frames[0]
        left, right = frame.left_image(), frame.right_image()
        # The twin's search range for this camera, with our default matcher settings.
        rng_d = stereo_matcher_params(PROFILES["flash"], float(flash.calibration.K[0, 0]))
        params = SgbmParams(
            min_disparity=rng_d.min_disparity, num_disparities=rng_d.num_disparities
        )
        t, disp = _median_time(lambda: compute_disparity(left, right, params), runs)
        mp = left.shape[0] * left.shape[1] / 1e6
        rows.append((f"SGBM default, twin flash {mp:.2f} MP", t,
                     f"{100 * np.isfinite(disp).mean():.0f} % valid"))  # type: ignore[arg-type]  # fmt: skip
        cloud = frame.cloud()
        sub = cloud.select(np.sort(rng.choice(len(cloud), min(300_000, len(cloud)), False)))

        def sor_normals() -> int:
            kept, _ = remove_statistical_outliers(sub)
            return len(estimate_normals(kept))

        t, kept = _median_time(sor_normals, runs)
        rows.append(("SOR (k 10, 1 std) + normals (10 mm)", t, f"{len(sub)} -> {kept} points"))
        t, res = _median_time(lambda: level_ground(cloud), runs)
        rows.append(("levelling (flash frame)", t, _tilt_note(res, frame)))  # type: ignore[arg-type]
        if level_frames:
            rows.append(_levelling_figures(Path(tmp), level_frames, level_seed))

        s7 = generate_dataset(Path(tmp) / "s7", "s7", seed, frames=5, scale=0.5, stereo=False)
        clouds = [f.cloud() for f in s7.frames]
        clouds = [c.select(np.sort(rng.choice(len(c), min(200_000, len(c)), False)))
                  for c in clouds]  # fmt: skip
        odo = np.array([f.odometry for f in s7.frames])
        truth = np.array([f.pose for f in s7.frames])
        stitch_clouds(clouds[:2], odo[:2])  # warm-up: Open3D's first call pays set-up costs
        for name, o in (("with odometry", odo), ("from identity", None)):
            t, res = _median_time(lambda o=o: stitch_clouds(clouds, o), runs)
            rows.append((f"stitch 5 x {len(clouds[0]) // 1000}k, {name}", t,
                         _pose_note(res.pose_arrays(), truth)))  # type: ignore[attr-defined]  # fmt: skip
    width = max(len(r[0]) for r in rows)
    print(f"{'stage':<{width}}  wall s   CPU s  notes   (medians of {runs} runs)")
    for name, (wall, cpu), note in rows:
        print(f"{name:<{width}}  {wall:6.3f}  {cpu:6.3f}  {note}")


def _tilt_note(res: object, frame: object) -> str:
    from pipeline.twin.labels import GROUND

    labels = frame.labels()  # type: ignore[attr-defined]
    ground = res.cloud.xyz[labels == GROUND]  # type: ignore[attr-defined]
    if len(ground) < 3:
        return "no ground points to check"
    tilt = np.degrees(surface_tilt_rad(ground))
    return f"tilt left in the twin's soil (area-weighted plane) {tilt:.2f} deg"


def _pose_note(est: np.ndarray, truth: np.ndarray) -> str:
    worst_t, worst_r = 0.0, 0.0
    for i in range(1, len(truth)):
        d = np.linalg.inv(np.linalg.inv(truth[i - 1]) @ truth[i]) @ (
            np.linalg.inv(est[i - 1]) @ est[i]
        )
        worst_t = max(worst_t, float(np.linalg.norm(d[:3, 3])))
        worst_r = max(worst_r, float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    return f"worst pair error {1000 * worst_t:.1f} mm, {np.degrees(worst_r):.2f} deg"


@bench_app.command("frontend")
def bench_frontend(
    runs: Annotated[int, typer.Option(min=1, help="runs per stage (median reported)")] = 5,
    seed: Annotated[int, typer.Option(help="twin seed")] = 0,
    level_frames: Annotated[
        int, typer.Option(min=0, help="also level this many twin flash frames, one per seed")
    ] = 0,
    level_seed: Annotated[
        int, typer.Option(help="seed of the first of them (levelling was tuned on 0-23)")
    ] = 100,
) -> None:
    """Time each front-end stage on twin data (and the real aloe pair); print medians."""
    run_frontend_bench(runs, seed, level_frames, level_seed)
