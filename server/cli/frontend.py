"""Front-end commands: ``calibrate``, ``stereo disparity``, ``stereo cloud``, ``stitch``,
``level``: argument parsing and printing over :mod:`pipeline.frontend`.

Option defaults come from the library's parameter models (:mod:`server.cli.common`); the
library is imported inside each command, so a command loads only the stages it runs.
"""

from __future__ import annotations

import glob
import math
from pathlib import Path
from typing import Annotated

import typer

from pipeline.frontend.calibration import CalibrationParams
from pipeline.frontend.level import LevelParams
from pipeline.frontend.params import SgbmParams, StitchParams
from server.cli.common import build_model, default, fail, read_model, vector_text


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


def calibrate(
    left: Annotated[str, typer.Option(help="glob of the left chessboard images, e.g. 'L*.jpg'")],
    right: Annotated[str, typer.Option(help="glob of the right images (same sort order)")],
    out: Annotated[Path, typer.Option(help="calibration JSON to write")],
    board: Annotated[str, typer.Option(help="inner corners COLSxROWS")] = "x".join(
        map(str, default(CalibrationParams, "board"))
    ),
    square: Annotated[float, typer.Option(help="chessboard square side, metres")] = default(
        CalibrationParams, "square_m"
    ),
) -> None:
    """Calibrate a stereo pair from chessboard images; print RMS and rejected pairs."""
    from pipeline.frontend.calibration import calibrate_stereo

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


NumDisp = Annotated[int, typer.Option(help="disparity search range, full-resolution px")]
Block = Annotated[int, typer.Option(help="SGBM block size (odd)")]
Down = Annotated[int, typer.Option(help="shrink the images this many times before matching")]
LrCheck = Annotated[
    bool, typer.Option(help="also match right-to-left and drop inconsistent pixels (2.4x time)")
]


def _sgbm(num_disparities: int, block_size: int, downsample: int, lr_check: bool) -> SgbmParams:
    return build_model(
        SgbmParams,
        "stereo parameters",
        num_disparities=num_disparities,
        block_size=block_size,
        downsample=downsample,
        lr_check=lr_check,
    )


def disparity(
    left: Annotated[Path, typer.Argument(help="rectified left image")],
    right: Annotated[Path, typer.Argument(help="rectified right image")],
    out: Annotated[Path, typer.Option(help=".npy to write: float32 px of the left image, NaN")],
    num_disparities: NumDisp = default(SgbmParams, "num_disparities"),
    block_size: Block = default(SgbmParams, "block_size"),
    downsample: Down = default(SgbmParams, "downsample"),
    lr_check: LrCheck = default(SgbmParams, "lr_check"),
) -> None:
    """Disparity map of a rectified pair (StereoSGBM), saved as float32 .npy."""
    import numpy as np

    from pipeline.cloud import atomic_write
    from pipeline.frontend.stereo import compute_disparity, read_image

    params = _sgbm(num_disparities, block_size, downsample, lr_check)
    disp = compute_disparity(read_image(left), read_image(right), params)
    with atomic_write(out) as f:
        np.save(f, disp)
    valid = float(np.isfinite(disp).mean())
    print(f"wrote {out}: {disp.shape[1]}x{disp.shape[0]}, {100 * valid:.1f} % valid")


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
    num_disparities: NumDisp = default(SgbmParams, "num_disparities"),
    block_size: Block = default(SgbmParams, "block_size"),
    downsample: Down = default(SgbmParams, "downsample"),
    lr_check: LrCheck = default(SgbmParams, "lr_check"),
    max_depth: Annotated[float | None, typer.Option(help="drop points farther, metres")] = None,
) -> None:
    """Rectify (unless the camera is already rectified), match and reproject to a cloud."""
    from pipeline.cloud import write_cloud
    from pipeline.frontend.calibration import check_image_size, load_calibration, rectify_pair
    from pipeline.frontend.stereo import compute_disparity, disparity_to_cloud, read_image

    cal = load_calibration(calib)
    params = _sgbm(num_disparities, block_size, downsample, lr_check)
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


def _mm(value_m: float | None) -> str:
    return "-" if value_m is None else f"{1000 * value_m:.2f}"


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
    max_depth: Annotated[
        float, typer.Option(help="match only points nearer than this along the optical axis, m")
    ] = default(StitchParams, "max_depth_m"),
    params_file: Annotated[
        Path | None, typer.Option("--params", help="StitchParams JSON (overrides --max-depth)")
    ] = None,
    strict: Annotated[
        bool, typer.Option(help="fail (and write nothing) if a pair kept its start pose")
    ] = False,
) -> None:
    """Stitch clouds by chained point-to-plane ICP (from odometry or from identity)."""
    import sys

    from pipeline.cloud import read_cloud, write_cloud
    from pipeline.frontend.stitch import read_poses, stitch_clouds, write_poses

    odo = None if odometry is None else read_poses(odometry)
    if odo is not None and len(odo) != len(frames):
        fail(f"{odometry} holds {len(odo)} poses but {len(frames)} frames were given")
    if params_file is not None:
        params = read_model(params_file, StitchParams, "stitching parameters")
    else:
        params = build_model(StitchParams, "stitching parameters", max_depth_m=max_depth)
    clouds = [read_cloud(f) for f in frames]
    res = stitch_clouds(clouds, odo, params)
    for p in res.pairs:
        how = "ICP" if p.accepted else f"kept {p.start}"
        print(
            f"{frames[p.index].name} -> {frames[p.index - 1].name}: {how}, fitness "
            f"{p.fitness:.3f} (start {p.start_fitness:.3f}), RMSE {_mm(p.rmse_m)} mm (start "
            f"{_mm(p.start_rmse_m)}), noise {_mm(p.noise_m)} mm, correction "
            f"{1000 * p.correction_m:.1f} mm / {math.degrees(p.correction_rad):.2f} deg"
            + ("" if p.accepted else f": {p.reason}")
        )
    kept = [p for p in res.pairs if not p.accepted]
    if kept:
        names = "; ".join(
            f"{frames[p.index].name} -> {frames[p.index - 1].name} ({p.reason})" for p in kept
        )
        message = f"kept the start pose for {len(kept)} of {len(res.pairs)} pairs: {names}"
        if strict:
            fail(f"{message}; nothing written (--strict)")
        print(f"warning: {message}", file=sys.stderr)
    write_cloud(res.cloud, out)
    if poses_out is not None:
        write_poses(res.poses, poses_out)
    print(f"wrote {out}: {len(res.cloud)} points")


def level(
    cloud_in: Annotated[Path, typer.Argument(metavar="IN", help="cloud to level")],
    out: Annotated[Path, typer.Option(help="levelled cloud: ground at z = 0, +z up")],
    transform_out: Annotated[
        Path | None, typer.Option(help="write the 4x4 row-major transform applied here")
    ] = None,
    up: Annotated[
        str,
        typer.Option(
            help="roughly which way is up in the input: x,y,z (the default is a camera "
            "frame's; 0,0,1 for a world frame) or 'any'"
        ),
    ] = vector_text(default(LevelParams, "up_hint")),
) -> None:
    """Find the ground by RANSAC on brown points and rotate it to z = 0."""
    import json

    import numpy as np

    from pipeline.cloud import atomic_write, parse_vector, read_cloud, write_cloud
    from pipeline.frontend.level import level_ground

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
