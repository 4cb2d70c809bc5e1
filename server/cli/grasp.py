"""``stalkbot detect grasp``: pipeline C (thesis chapter 7) on a cloud or on stitched frames.

Frames and up. A single CLOUD is taken as it is; ``--up`` gives the vertical in its frame. The
default, 0,-1,0, is "up" for a mast camera's own frame (OpenCV axes: y points down) held level;
give ``--up 0,0,1`` for a cloud in a world or robot frame. With ``--frames`` the clouds are the
camera's frames, stitched from ``--odometry`` (a JSON list of 4x4 ``T_world_camera``); the
result is in the first frame's camera frame and ``up`` defaults to world +z seen from the first
odometry pose.

Reach. ``--reach-center x,y,z --reach-radius R`` (metres, in the cloud's frame; with ``--frames`` in
the last frame's camera frame, where the robot stopped) prunes to a ball; adding ``--reach-height
LO,HI`` makes it an upright cylinder around ``up`` through the centre, between those heights above
it. ``--arm-ik`` instead uses the hardware's inverse kinematics (:mod:`hardware.kinematics`, link
lengths and stage stroke from ``--robot-config`` or the defaults) with the robot standing where the
last frame was taken and the camera on its mast at :data:`hardware.reach.MAST_CAMERA_IN_ROBOT`
(thesis 7.2: 1.0 m above the ground, 25 mm in front of the stage, looking level across the row to
the robot's left); the reach sphere/cylinder, when also given, prunes first. Without any of them
nothing is pruned for reach and ``reachable`` is null.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.cloud import CAMERA_UP, parse_vector
from pipeline.grasp.params import (
    DEFAULT_PRESET,
    PRESETS,
    GraspParams,
    ReachCylinder,
    ReachSphere,
    preset,
)
from server.cli.common import fail, read_model, vector_text

PresetOption = Annotated[
    str, typer.Option("--preset", help=f"parameter set: {' or '.join(PRESETS)}")
]
GraspParamsOption = Annotated[
    Path | None, typer.Option("--params", help="GraspParams JSON (overrides --preset)")
]


def parse_vec3(text: str, option: str) -> tuple[float, float, float]:
    """``"x,y,z"`` as three floats, or a one-line error naming ``option``."""
    x, y, z = parse_vector(text, option)
    return float(x), float(y), float(z)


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
        typer.Option(
            help=f"vertical x,y,z in the cloud frame [{vector_text(CAMERA_UP)}; from odometry "
            "with --frames]"
        ),
    ] = None,
    reach_center: Annotated[
        str | None, typer.Option(help="reach centre x,y,z in the cloud frame, m")
    ] = None,
    reach_radius: Annotated[float | None, typer.Option(help="reach radius, m")] = None,
    reach_height: Annotated[
        str | None, typer.Option(help="LO,HI: cylinder reach heights above the centre, m")
    ] = None,
    preset_name: PresetOption = DEFAULT_PRESET,
    params_file: GraspParamsOption = None,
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
    reach = None
    if arm_ik:
        from hardware.config import RobotConfig
        from hardware.reach import arm_reachability

        what = "a robot configuration"
        config = None if robot_config is None else read_model(robot_config, RobotConfig, what)
        reach = arm_reachability(config)
    from pipeline.cloud import read_cloud
    from pipeline.frontend.stitch import read_poses
    from pipeline.grasp.detect import detect_grasp_points, detect_grasp_points_in_frames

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
        result = detect_grasp_points(loaded[0], params, up=up_vec or CAMERA_UP, reachable=reach)
    result = result.model_copy(update={"timings_s": {"load": t_load, **result.timings_s}})
    result.write(json_out)
    summary = f"{len(result.grasp_points)} grasp points on {len(result.stalks)} stalks"
    dropped = result.model_extra.get("dropped_grasp_points") or []
    if dropped:
        summary += f" ({len(dropped)} more failed the stalk check)"
    for warning in result.model_extra.get("warnings") or []:
        typer.echo(f"warning: {warning}", err=True)
    typer.echo(summary if result.reason is None else f"{summary}: {result.reason}")
