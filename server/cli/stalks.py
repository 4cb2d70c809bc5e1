"""``stalkbot detect stalks``: pipeline B (thesis chapter 6) on a stitched cloud.

It takes a stitched cloud in any frame: the ground is found (RANSAC on the brown points, the
camera at the origin above it) and levelled, and the stalks are reported in the input frame.
``--up`` gives the cloud's rough vertical: a plane far from it is not taken for the ground, and
if no ground is found the lowest points along ``--up`` are (without ``--up`` that is an error).
Given a dataset folder (a twin, a capture, an ingested recording), its frames are stitched by
ICP from their odometry (as a run on a dataset is, :func:`pipeline.registry.stitched_frames`) and
``--up`` defaults to the world's +z in the first frame, where the result is.
``--set published`` runs the thesis's method and values (Table 6.1), ``--set default`` (the
default) our improved one; ``--params FILE`` reads a StalkParams JSON.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.stalks.params import DEFAULT_SET, PARAMETER_SETS, StalkParams
from server.cli.common import fail, read_model


def load_stalk_params(set_name: str, params_file: Path | None) -> StalkParams:
    """The named parameter set, or a StalkParams JSON file."""
    if params_file is not None:
        return read_model(params_file, StalkParams, "stalk parameters")
    if set_name not in PARAMETER_SETS:
        fail(f"unknown parameter set {set_name!r}; choose one of {', '.join(PARAMETER_SETS)}")
    return PARAMETER_SETS[set_name]()


def detect_stalks(
    cloud: Annotated[
        Path,
        typer.Argument(help="stitched cloud (PLY, PCD or NPZ), metres, or a dataset folder"),
    ],
    json_out: Annotated[Path, typer.Option("--json", help="write the result JSON here")],
    up: Annotated[
        str | None, typer.Option(help="the cloud's rough vertical x,y,z (see the module doc)")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="StalkParams JSON (overrides --set)")
    ] = None,
    set_name: Annotated[
        str, typer.Option("--set", help=f"parameter set: {', '.join(PARAMETER_SETS)}")
    ] = DEFAULT_SET,
    levelled: Annotated[
        bool, typer.Option(help="the cloud already has ground z = 0 and +z up")
    ] = False,
) -> None:
    """Find the stalks of a stitched cloud; print a summary, write the result JSON."""
    import numpy as np

    from pipeline.cloud import parse_vector, read_cloud
    from pipeline.stalks.detect import detect_stalks as detect
    from pipeline.twin.dataset import MANIFEST

    p = load_stalk_params(set_name, params)
    up_vec = None if up is None else parse_vector(up, "--up")
    t0 = time.perf_counter()
    frames = None
    stitch: dict[str, float] = {}
    if cloud.is_dir() and (cloud / MANIFEST).is_file():
        from pipeline.registry import stitched_frames
        from pipeline.twin.dataset import load_dataset
        from server.services.tasks import dataset_frames

        ds = load_dataset(cloud)
        loaded = dataset_frames(ds)
        frames = len(loaded.clouds)
        load_s = time.perf_counter() - t0
        pc, stitch_s = stitched_frames(loaded)
        stitch = {"stitch": stitch_s}
        if up_vec is None:
            up_vec = np.asarray(loaded.world_up)
    else:
        pc = read_cloud(cloud)
        load_s = time.perf_counter() - t0
    result = detect(pc, p, up=up_vec, levelled=levelled)
    result.timings_s = {"load": load_s, **stitch, **result.timings_s}
    result.write(json_out)
    total = sum(result.timings_s.values())
    summary = {"stalks": len(result.stalks), "points": len(pc), "time_s": round(total, 3)}
    if frames is not None:
        summary["frames"] = frames
    print(json.dumps({**summary, "json": str(json_out)}))
