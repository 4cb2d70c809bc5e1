"""``stalkbot detect grasp`` and ``stalkbot bench grasp``: pipeline C (thesis chapter 7).

Frames and up. A single CLOUD is taken as it is; ``--up`` gives the vertical in its frame. The
default, 0,-1,0, is "up" for a mast camera's own frame (OpenCV axes: y points down) held level;
give ``--up 0,0,1`` for a cloud in a world or robot frame. With ``--frames`` the clouds are the
camera's frames, stitched from ``--odometry`` (a JSON list of 4x4 ``T_world_camera``); the
result is in the first frame's camera frame and ``up`` defaults to world +z seen from the first
odometry pose.

Reach. ``--reach-center x,y,z --reach-radius R`` (metres, in the cloud's frame; with
``--frames`` in the last frame's camera frame, where the robot stopped) prunes to a ball;
adding ``--reach-height LO,HI`` makes it an upright cylinder around ``up`` through the centre,
between those heights above it. ``--arm-ik`` instead uses the hardware's inverse kinematics
(:mod:`hardware.kinematics`, link lengths and stage stroke from ``--robot-config`` or the
defaults) with the robot standing where the last frame was taken and the camera on its mast at
:data:`MAST_CAMERA_IN_ROBOT` (thesis 7.2: 1.0 m above the ground, 25 mm in front of the stage,
looking level across the row to the robot's left); the reach sphere/cylinder, when also given,
prunes first. Without any of them nothing is pruned for reach and ``reachable`` is null.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from pipeline.cloud import read_cloud
from pipeline.frontend.stitch import read_poses
from pipeline.grasp import (
    GraspParams,
    ReachCylinder,
    ReachSphere,
    apply_rigid,
    detect_grasp_points,
    detect_grasp_points_in_frames,
    preset,
)
from pipeline.grasp.params import PRESETS, Reachability
from pipeline.twin.labels import STALK_BASE
from server.cli.app import bench_app, detect_app, fail, read_model

MAST_CAMERA_IN_ROBOT = np.array(
    [[1.0, 0.0, 0.0, 0.025], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
)
"""T_robot_camera of the S7 on the mast (thesis 7.2): camera x = robot +x (forward), camera y
(down) = robot -z, optical axis = robot +y (left, towards the row); 1.0 m up, 25 mm ahead of the
stage axis (the robot frame's origin is the stage's foot on the ground)."""


def arm_reachability(robot_config: Path | None) -> Reachability:
    """Points in the mast camera's frame -> reachable by the arm's IK (:mod:`hardware`)."""
    from hardware.config import RobotConfig
    from hardware.kinematics import inverse

    if robot_config is None:
        config = RobotConfig()
    else:
        config = read_model(robot_config, RobotConfig, "a robot configuration")

    def reachable(xyz: np.ndarray) -> np.ndarray:
        return inverse(config.arm, config.stage, apply_rigid(xyz, MAST_CAMERA_IN_ROBOT)).ok

    return reachable


def parse_vec3(text: str, option: str) -> tuple[float, float, float]:
    """``"x,y,z"`` as three floats, or a one-line error naming ``option``."""
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)):
        fail(f"{option} must be three numbers separated by commas (x,y,z), got {text!r}")
    return values  # type: ignore[return-value]


def load_params(
    preset_name: str,
    params_file: Path | None,
    reach_center: str | None,
    reach_radius: float | None,
    reach_height: str | None,
) -> GraspParams:
    """The preset (or a GraspParams JSON file) with the reach options applied."""
    if params_file is not None:
        params = read_model(params_file, GraspParams, "grasp parameters")
    else:
        params = preset(preset_name)
    if (reach_center is None) != (reach_radius is None):
        fail("give both --reach-center and --reach-radius, or neither")
    if reach_height is not None and reach_center is None:
        fail("--reach-height needs --reach-center and --reach-radius")
    if reach_center is None or reach_radius is None:
        return params
    center = parse_vec3(reach_center, "--reach-center")
    if not reach_radius > 0:
        fail(f"--reach-radius must be positive (metres), got {reach_radius}")
    if reach_height is None:
        reach: ReachSphere | ReachCylinder = ReachSphere(center_m=center, radius_m=reach_radius)
    else:
        lo_hi = reach_height.split(",")
        try:
            lo, hi = (float(v) for v in lo_hi)
        except ValueError:
            fail(f"--reach-height must be two numbers LO,HI in metres, got {reach_height!r}")
        if not lo < hi:
            fail(f"--reach-height must have LO < HI, got {reach_height!r}")
        reach = ReachCylinder(center_m=center, radius_m=reach_radius, z_min_m=lo, z_max_m=hi)
    return params.model_copy(update={"reach": reach})


@detect_app.command("grasp")
def detect_grasp(
    clouds: Annotated[
        list[Path], typer.Argument(help="a cloud, or with --frames the frames to stitch")
    ],
    json_out: Annotated[Path, typer.Option("--json", help="write the result JSON here")],
    frames: Annotated[
        bool, typer.Option("--frames", help="the clouds are camera frames to stitch")
    ] = False,
    odometry: Annotated[
        Path | None, typer.Option(help="JSON list of 4x4 T_world_camera, one per frame")
    ] = None,
    up: Annotated[
        str | None,
        typer.Option(help="vertical x,y,z in the cloud frame [0,-1,0; from odometry w/ frames]"),
    ] = None,
    reach_center: Annotated[
        str | None, typer.Option(help="reach centre x,y,z in the cloud frame, m")
    ] = None,
    reach_radius: Annotated[float | None, typer.Option(help="reach radius, m")] = None,
    reach_height: Annotated[
        str | None, typer.Option(help="LO,HI: cylinder reach heights above the centre, m")
    ] = None,
    preset_name: Annotated[
        str, typer.Option("--preset", help=f"parameter set: {' or '.join(PRESETS)}")
    ] = "tuned",
    params_file: Annotated[
        Path | None, typer.Option("--params", help="GraspParams JSON (overrides --preset)")
    ] = None,
    arm_ik: Annotated[
        bool, typer.Option("--arm-ik", help="reach = the arm's IK, robot at the last frame")
    ] = False,
    robot_config: Annotated[
        Path | None, typer.Option(help="hardware RobotConfig JSON for --arm-ik")
    ] = None,
) -> None:
    """Grasp points of a mast-camera cloud (or stitched frames), as result JSON."""
    params = load_params(preset_name, params_file, reach_center, reach_radius, reach_height)
    up_vec = None if up is None else parse_vec3(up, "--up")
    if len(clouds) > 1 and not frames:
        fail(f"got {len(clouds)} clouds; give --frames (and --odometry) to stitch them")
    if frames and odometry is None:
        fail("--frames needs --odometry POSES.json (one 4x4 T_world_camera per frame)")
    if robot_config is not None and not arm_ik:
        fail("--robot-config is only used with --arm-ik")
    reach = arm_reachability(robot_config) if arm_ik else None
    t0 = time.perf_counter()
    loaded = [read_cloud(c) for c in clouds]
    t_load = time.perf_counter() - t0
    if frames:
        poses = read_poses(odometry)  # type: ignore[arg-type]
        if len(poses) != len(loaded):
            fail(f"{odometry}: {len(poses)} poses for {len(loaded)} frames; give one per frame")
        result = detect_grasp_points_in_frames(
            loaded, poses, params, up=up_vec, reachable=reach, reach_frame=-1
        )
    else:
        result = detect_grasp_points(
            loaded[0], params, up=up_vec or (0.0, -1.0, 0.0), reachable=reach
        )
    result = result.model_copy(update={"timings_s": {"load": t_load, **result.timings_s}})
    result.write(json_out)
    summary = f"{len(result.grasp_points)} grasp points on {len(result.stalks)} stalks"
    typer.echo(summary if result.reason is None else f"{summary}: {result.reason}")


def reachable_visible_stalks(
    xyz: np.ndarray, labels: np.ndarray, reachable: Reachability, min_points: int
) -> set[int]:
    """Truth ids of the stalks with at least ``min_points`` labelled points the arm reaches."""
    stalk = labels >= STALK_BASE
    ok = stalk & reachable(xyz) if stalk.any() else stalk
    ids, counts = np.unique(labels[ok] - STALK_BASE, return_counts=True)
    return {int(i) for i in ids[counts >= min_points]}


@bench_app.command("grasp")
def bench_grasp(
    scenes: Annotated[int, typer.Option(help="twin s7 datasets to run", min=1)] = 30,
    seed: Annotated[int, typer.Option(help="seed of the first scene")] = 1000,
    frames: Annotated[int, typer.Option(help="frames per dataset", min=2)] = 5,
    scale: Annotated[float, typer.Option(help="twin image scale (1 = full S7 resolution)")] = 0.5,
    preset_name: Annotated[
        str, typer.Option("--preset", help=f"parameter set: {' or '.join(PRESETS)}")
    ] = "tuned",
    params_file: Annotated[
        Path | None, typer.Option("--params", help="GraspParams JSON (overrides --preset)")
    ] = None,
    data_dir: Annotated[
        Path | None, typer.Option(help="keep/reuse the generated datasets here (default: temp)")
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="also write the figures as JSON")
    ] = None,
) -> None:
    """Precision, coverage and per-stage median times of pipeline C on twin s7 scenes.

    Each scene: 5 frames (truth-depth clouds with the twin's stereo noise, no SGBM), stitched
    from their drifting odometry, grasp points with the arm's IK reach (robot at the last
    frame, :data:`MAST_CAMERA_IN_ROBOT`). Precision: share of grasp points within a true
    stalk's radius + 15 mm of its axis. Coverage: share of the reachable, visible stalks (at
    least the truth's ``min_visible_points`` labelled points inside the arm's reach, true
    poses) with a correct grasp point. Times are wall-clock medians (and CPU seconds).
    """
    from pipeline.evaluate import score_grasp_points
    from pipeline.twin import generate_dataset, load_dataset

    params = load_params(preset_name, params_file, None, None, None)
    reach = arm_reachability(None)
    rows: list[dict[str, float]] = []
    timings: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-grasp-") as tmp:
        root = data_dir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for k in range(scenes):
            s = seed + k
            path = root / f"s7-{s}-f{frames}-x{scale:g}"
            if not (path / "manifest.json").exists():
                generate_dataset(path, "s7", s, frames=frames, scale=scale, stereo=False)
            ds = load_dataset(path)
            clouds = [f.cloud() for f in ds.frames]
            odo = np.stack([f.odometry for f in ds.frames])  # type: ignore[arg-type]
            cpu0 = time.process_time()
            result = detect_grasp_points_in_frames(
                clouds, odo, params, reachable=reach, reach_frame=-1
            )
            cpu = time.process_time() - cpu0
            notes = result.model_extra.get("stitch_notes") or []
            cam0 = np.linalg.inv(ds.frames[0].pose)
            truth = ds.truth.transformed(cam0, frame="camera0")
            ev = score_grasp_points(result.grasp_points, truth)
            # Which stalks the arm could grip: labelled points placed by the true poses, in
            # the robot's (last) camera frame.
            last = np.linalg.inv(ds.frames[-1].pose)
            xyz = np.concatenate(
                [c.transformed(last @ f.pose).xyz for c, f in zip(clouds, ds.frames, strict=True)]
            )
            labels = np.concatenate([f.labels() for f in ds.frames])
            required = reachable_visible_stalks(xyz, labels, reach, truth.min_visible_points)
            covered = {i for i in ev.per_point_truth_ids if i is not None} & required
            rows.append(
                {
                    "seed": s,
                    "points": sum(len(c) for c in clouds),
                    "grasp_points": len(ev.per_point_truth_ids),
                    "wrong": ev.wrong,
                    "required": len(required),
                    "covered": len(covered),
                    "cpu_s": cpu,
                }
            )
            timings.append(result.timings_s)
            typer.echo(
                f"seed {s}: {len(result.grasp_points)} grasp points, {ev.wrong} wrong, "
                f"{len(covered)}/{len(required)} reachable stalks covered, "
                f"{result.timings_s['total']:.2f} s wall, {cpu:.2f} s CPU"
                + (f", {len(notes)} of {frames - 1} pairs by odometry only" if notes else "")
            )
    figures = summarize(rows, timings)
    figures["preset"] = preset_name if params_file is None else str(params_file)
    text = json.dumps(figures, indent=2)
    typer.echo(text)
    if json_out is not None:
        json_out.write_text(text + "\n")


def summarize(rows: list[dict[str, float]], timings: list[dict[str, float]]) -> dict[str, object]:
    """Totals, precision, coverage and median times over the benchmark's scenes."""
    total = sum(r["grasp_points"] for r in rows)
    wrong = sum(r["wrong"] for r in rows)
    required = sum(r["required"] for r in rows)
    covered = sum(r["covered"] for r in rows)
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
