"""``stalkbot demo``: the main job on embedded defaults, end to end on a digital-twin field.

It generates one twin dataset per camera profile and runs everything that exists on it, the way
the robot would in the field:

1. flash camera (thesis ch. 6): stitch 5 frames from odometry, extract stalks (pipeline B),
   score against the twin's truth;
2. mast S7 camera (ch. 7): grasp points from 5 odometry-stitched frames (pipeline C), scored;
   the arm then reaches the first reachable one on the simulated robot among the twin's
   stalks, grips it and takes a penetrometer reading;
3. arm DUO3D camera (ch. 5): the cylinder RANSAC target (pipeline A), scored.

Detection runs on the twin's truth-depth clouds with its stereo noise model (the fast path);
the twin's OpenCV stereo reconstructions are made too when ``--stereo`` is given.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from pydantic import BaseModel, ConfigDict, Field
from rich.console import Console
from rich.table import Table

from server.cli.common import build_model, default

F64 = np.ndarray


class DemoParams(BaseModel):
    """The demo's twin fields: ``seed`` (7 shows every pipeline at work), image ``scale``, and
    whether to make the twin's OpenCV stereo clouds too."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(7, ge=0)
    scale: float = Field(0.5, gt=0.0, le=1.0)
    stereo: bool = False


def _up_in_camera(pose: F64) -> F64:
    return pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def demo(
    out: Annotated[
        Path | None, typer.Option(help="keep the generated datasets here (default: a temp dir)")
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the twin fields", min=0)] = default(
        DemoParams, "seed"
    ),
    scale: Annotated[float, typer.Option(help="twin image scale in (0, 1]")] = default(
        DemoParams, "scale"
    ),
    stereo: Annotated[
        bool, typer.Option(help="also reconstruct frames by OpenCV stereo")
    ] = default(DemoParams, "stereo"),
) -> None:
    """Generate a twin field, run every pipeline and a simulated reading, print a summary."""
    from hardware.reach import arm_reachability, robot_pose, to_robot
    from hardware.sim.run import simulate_reading
    from hardware.sim.stalks import from_truth
    from pipeline.cylinder.detect import detect_cylinders
    from pipeline.evaluate import match_stalks, score_grasp_points
    from pipeline.frontend.stitch import stitch_clouds
    from pipeline.grasp import detect_grasp_points_in_frames
    from pipeline.grasp.params import GraspParams
    from pipeline.stalks.bench import scored_truth
    from pipeline.stalks.detect import detect_stalks
    from pipeline.stalks.params import StalkParams
    from pipeline.twin import generate_dataset

    build_model(DemoParams, "demo settings", seed=seed, scale=scale, stereo=stereo)
    console = Console()
    with tempfile.TemporaryDirectory(prefix="stalkbot-demo-") as tmp:
        root = out if out is not None else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        table = Table(title=f"stalkbot demo (twin seed {seed}, scale {scale})")
        for col in ("step", "result", "seconds"):
            table.add_column(col)

        def timed_generate(profile: str, frames: int) -> tuple[object, float]:
            t0 = time.perf_counter()
            with console.status(f"generating the {profile} twin ({frames} frames)"):
                ds = generate_dataset(
                    root / profile, profile, seed, frames=frames, scale=scale, stereo=stereo
                )
            return ds, time.perf_counter() - t0

        # 1. Pipeline B on a stitched flash cloud.
        flash, t_gen = timed_generate("flash", 5)
        table.add_row(
            "twin flash, 5 frames", f"{len(flash.truth.stalks)} true stalks", f"{t_gen:.1f}"
        )
        t0 = time.perf_counter()
        frames = [f.cloud() for f in flash.frames]
        stitched = stitch_clouds(frames, [f.odometry for f in flash.frames])
        result_b = detect_stalks(
            stitched.cloud, StalkParams.improved(), up=_up_in_camera(flash.frames[0].pose)
        )
        # Far-row stalks seen through the gaps count as optional (pipeline/stalks/bench.py).
        truth_b = scored_truth(flash.truth).transformed(
            np.linalg.inv(flash.frames[0].pose), "camera0"
        )
        s = match_stalks(result_b.stalks, truth_b).scores
        table.add_row(
            "B: stalks in stitched cloud",
            f"{len(result_b.stalks)} found: P {s.precision:.2f} R {s.recall:.2f} F1 {s.f1:.2f}",
            f"{time.perf_counter() - t0:.2f}",
        )

        # 2. Pipeline C on the mast camera, then the arm on the first reachable grasp point.
        s7, t_gen = timed_generate("s7", 5)
        table.add_row("twin s7, 5 frames", f"{len(s7.truth.stalks)} true stalks", f"{t_gen:.1f}")
        t0 = time.perf_counter()
        poses = [f.pose for f in s7.frames]
        # The robot stopped at the last frame; the arm's IK decides what it can reach.
        result_c = detect_grasp_points_in_frames(
            [f.cloud() for f in s7.frames],
            [f.odometry for f in s7.frames],
            GraspParams.tuned(),
            reachable=arm_reachability(),
            reach_frame=-1,
        )
        truth_c = s7.truth.transformed(np.linalg.inv(poses[0]), "camera0")
        g = score_grasp_points(result_c.grasp_points, truth_c)
        table.add_row(
            "C: grasp points",
            f"{len(result_c.grasp_points)} points: {g.correct} on stalks, "
            f"{len(g.covered_truth_ids)} stalks covered"
            + (f" ({result_c.reason})" if result_c.reason else ""),
            f"{time.perf_counter() - t0:.2f}",
        )
        reachable = [p for p in result_c.grasp_points if p.reachable]
        if reachable:
            t0 = time.perf_counter()
            # The simulated field is the twin's truth, so place the robot by the true pose.
            T_world_robot = robot_pose(poses[-1])
            target = to_robot(reachable[0].position, poses[0], T_world_robot)[0]
            stalks = from_truth(s7.truth.stalks, np.linalg.inv(T_world_robot))
            reading = simulate_reading(target, stalks=stalks, seed=seed)
            d = "-" if reading.diameter_m is None else f"{reading.diameter_m * 1000:.1f} mm"
            f_n = "-" if reading.peak_force_n is None else f"{reading.peak_force_n:.1f} N"
            why = f" ({reading.reason})" if reading.reason else ""
            table.add_row(
                "arm: penetrometer reading",
                f"{reading.outcome}{why}: diameter {d}, peak force {f_n}, "
                f"routine {reading.time_s:.1f} s simulated",
                f"{time.perf_counter() - t0:.2f}",
            )
        else:
            table.add_row("arm: penetrometer reading", "no reachable grasp point", "-")

        # 3. Pipeline A on the arm camera.
        duo, t_gen = timed_generate("duo3d", 1)
        table.add_row("twin duo3d, 1 frame", f"{len(duo.truth.stalks)} true stalks", f"{t_gen:.1f}")
        t0 = time.perf_counter()
        frame = duo.frames[0]
        det = detect_cylinders(frame.cloud(), up=_up_in_camera(frame.pose), seed=seed)
        res_a = det.result
        if res_a.target is None:
            verdict = f"no cylinder ({res_a.reason})"
        else:
            truth_a = duo.truth.transformed(np.linalg.inv(frame.pose), "camera")
            hit = match_stalks([res_a.stalks[res_a.target]], truth_a).scores.tp == 1
            radius = res_a.stalks[res_a.target].radius or 0.0
            verdict = (
                f"{len(res_a.stalks)} stalks, target {'is' if hit else 'is NOT'} a true stalk, "
                f"radius {radius * 1000:.1f} mm"
            )
        table.add_row("A: cylinder target", verdict, f"{time.perf_counter() - t0:.2f}")
        console.print(table)
        if out is not None:
            console.print(f"datasets kept in {root}")
