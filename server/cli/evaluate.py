"""``stalkbot evaluate``: score a detection result against ground truth."""

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from pipeline.evaluate import MatchParams, Truth, evaluate_result
from pipeline.results import DetectionResult, read_json
from server.cli.common import default, fail


def evaluate(
    result: Annotated[Path, typer.Argument(help="detection result JSON (stalkbot detect --json)")],
    truth: Annotated[Path, typer.Argument(help="truth JSON (twin truth.json or labels)")],
    pose: Annotated[
        Path | None,
        typer.Option(
            help="JSON 4x4 row-major T_truth_result: maps the result's frame into the "
            "truth's frame (e.g. the first frame's pose for a stitched twin cloud)"
        ),
    ] = None,
    max_angle: Annotated[float, typer.Option(help="axis angle tolerance, radians")] = default(
        MatchParams, "max_angle_rad"
    ),
    max_offset: Annotated[
        float, typer.Option(help="horizontal axis offset tolerance, m")
    ] = default(MatchParams, "max_offset_m"),
) -> None:
    """Print precision, recall, F1 (and grasp-point correctness) as JSON."""
    det = DetectionResult.read(result)
    tru = Truth.read(truth)
    if pose is not None:
        try:
            t = np.asarray(read_json(pose), dtype=np.float64)
        except (TypeError, ValueError):
            t = np.empty(0)
        if t.shape != (4, 4) or not np.isfinite(t).all():
            fail(f"{pose}: expected a 4x4 matrix of numbers (rows of 4), got {t.shape or 'none'}")
        tru = tru.transformed(np.linalg.inv(t), frame="result")
    params = MatchParams(max_angle_rad=max_angle, max_offset_m=max_offset)
    print(json.dumps(evaluate_result(det.stalks, det.grasp_points, tru, params), indent=2))
