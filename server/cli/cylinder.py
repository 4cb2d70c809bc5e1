"""``stalkbot detect cylinder``: pipeline A (thesis chapter 5) on one cloud."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.cylinder.params import CylinderParams
from server.cli.common import read_model


def load_params(path: Path | None) -> CylinderParams:
    """A :class:`CylinderParams` from a JSON file (missing keys take the defaults); the word
    ``thesis`` instead of a file gives :meth:`CylinderParams.thesis` (Table 5.1 as printed)."""
    if path is None:
        return CylinderParams()
    if str(path) == "thesis" and not path.exists():
        return CylinderParams.thesis()
    return read_model(path, CylinderParams, "valid cylinder parameters")


ParamsOption = Annotated[
    Path | None,
    typer.Option(help="CylinderParams JSON (missing keys: defaults), or 'thesis' (Table 5.1)"),
]


def detect_cylinder(
    cloud: Annotated[Path, typer.Argument(help="point cloud (PLY, PCD or NPZ), metres")],
    json_out: Annotated[Path, typer.Option("--json", help="where to write the result JSON")],
    up: Annotated[str, typer.Option(help="the vertical in the cloud's frame, x,y,z")] = "0,0,1",
    plane_height: Annotated[
        float | None,
        typer.Option(help="manipulation plane height along up, m (default: median of cloud)"),
    ] = None,
    params: ParamsOption = None,
    seed: Annotated[int | None, typer.Option(help="random seed, for repeatable runs")] = None,
) -> None:
    """Pipeline A (thesis ch. 5): find stalks as cylinders and pick the one to grasp."""
    from pipeline.cloud import parse_vector, read_cloud
    from pipeline.cylinder.detect import detect_cylinders

    up_vec = parse_vector(up, "--up")
    p = load_params(params)
    t = time.perf_counter()
    pc = read_cloud(cloud)
    load_s = time.perf_counter() - t
    det = detect_cylinders(pc, up=up_vec, plane_height_m=plane_height, params=p, seed=seed)
    res = det.result
    res.timings_s = {"load": load_s, **res.timings_s}
    res.write(json_out)
    if res.target is None:
        print(f"{res.reason}; wrote {json_out}")
    else:
        s = res.stalks[res.target]
        print(
            f"{len(res.stalks)} stalk(s); target {res.target}: radius {s.radius:.4f} m, "
            f"{s.score:.0f} votes of {p.repeats}; wrote {json_out}"
        )
