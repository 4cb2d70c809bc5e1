"""``stalkbot arm simulate``: one penetrometer routine on the simulated robot.

It places one upright stalk at the target (22 mm, 76 N unless ``--stalk-diameter`` /
``--rind-strength`` say otherwise), or takes the stalks of a twin dataset (``--twin``) with the
robot at ``--robot-pose x,y,yaw`` in the twin's world frame. It writes the reading's JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from hardware.faults import check_fault_name
from hardware.sim.run import simulate_reading
from hardware.sim.stalks import StalkGeometry, from_truth
from pipeline.cloud import atomic_write, parse_vector
from server.cli.common import argument_default, fail


def _twin_stalks(twin: Path, robot_pose: str) -> list[StalkGeometry]:
    from pipeline.twin.dataset import load_dataset

    x, y, yaw = parse_vector(robot_pose, "--robot-pose")
    c, s = math.cos(yaw), math.sin(yaw)
    T_world_robot = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    stalks = from_truth(load_dataset(twin).truth.stalks, np.linalg.inv(T_world_robot))
    if not stalks:
        fail(f"{twin}: the twin's truth has no stalks")
    return stalks


def simulate(
    target: Annotated[str, typer.Option(help="grasp point x,y,z in the robot frame, metres")],
    json_out: Annotated[Path, typer.Option("--json", help="write the reading JSON here")],
    stalk_diameter: Annotated[
        float | None, typer.Option(help="diameter of the stalk placed at the target, m")
    ] = None,
    rind_strength: Annotated[
        float | None, typer.Option(help="rind strength of the placed stalk, N")
    ] = None,
    twin: Annotated[
        Path | None, typer.Option(help="take the stalks from this twin dataset instead")
    ] = None,
    robot_pose: Annotated[
        str, typer.Option(help="with --twin: robot x,y (m) and yaw (rad) in the world")
    ] = "0,0,0",
    seed: Annotated[int, typer.Option(help="random seed of the simulation")] = argument_default(
        simulate_reading, "seed"
    ),
    fault: Annotated[
        str | None,
        typer.Option(
            help="inject a fault: encoder_dropout, comm_timeout, "
            "motor_stall, loadcell_saturation or vblock_stuck"
        ),
    ] = None,
    realtime: Annotated[bool, typer.Option(help="run at wall-clock speed")] = False,
) -> None:
    """Run one full gripping and penetrometer routine on the simulated robot."""
    if fault is not None:
        check_fault_name(fault)
    t = parse_vector(target, "--target")
    stalks = _twin_stalks(twin, robot_pose) if twin is not None else None
    reading = simulate_reading(
        t, stalks=stalks, diameter_m=stalk_diameter, rind_strength_n=rind_strength,
        seed=seed, fault=fault, realtime=realtime,
    )  # fmt: skip
    with atomic_write(json_out, "w") as f:
        f.write(json.dumps(reading.summary(), indent=2))  # type: ignore[arg-type]
    d = "-" if reading.diameter_m is None else f"{reading.diameter_m * 1000:.1f} mm"
    f_n = "-" if reading.peak_force_n is None else f"{reading.peak_force_n:.1f} N"
    why = f" ({reading.reason})" if reading.reason else ""
    print(f"{reading.outcome}{why}: diameter {d}, peak force {f_n}, {reading.time_s:.2f} s")
