"""``stalkbot detect stalks`` and ``stalkbot bench stalks``: pipeline B (thesis chapter 6).

``detect stalks CLOUD`` takes a stitched cloud in any frame: the ground is found (RANSAC on the
brown points, the camera at the origin above it) and levelled, and the stalks are reported in
the input frame. ``--up`` gives the cloud's rough vertical: a plane far from it is not taken for
the ground, and if no ground is found the lowest points along ``--up`` are (without ``--up``
that is an error). ``--set published`` runs the thesis's method and values (Table 6.1),
``--set default`` (the default) our improved one; ``--params FILE`` reads a StalkParams JSON.

``bench stalks`` scores both sets on twin scenes (discrete, thesis 6.2.1) and along a twin row
(continuous, 6.2.2) and prints per-stage median times; see :mod:`pipeline.stalks.bench`. The
scenes' stitched clouds (~2.6 M points at scale 0.5) are scored and timed twice: as they are,
and thinned to ``--thin-points`` (800,000, the issue's cloud size) by a uniform random subset
of their points. ``detect`` is the sum of the stages (voxel thinning, levelling, normals,
slices, lines, cylinder check) in wall time, ``detect_cpu`` the CPU time of all threads.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.cloud import atomic_write, parse_vector, read_cloud
from pipeline.evaluate import Scores
from pipeline.stalks.bench import (
    evaluate_discrete,
    evaluate_row,
    median_timings,
    row_dataset,
    scene_dataset,
)
from pipeline.stalks.detect import PARAMETER_SETS, StalkParams, detect_stalks
from server.cli.app import bench_app, detect_app, fail, read_model


def load_stalk_params(set_name: str, params_file: Path | None) -> StalkParams:
    """The named parameter set, or a StalkParams JSON file."""
    if params_file is not None:
        return read_model(params_file, StalkParams, "stalk parameters")
    if set_name not in PARAMETER_SETS:
        fail(f"unknown parameter set {set_name!r}; choose one of {', '.join(PARAMETER_SETS)}")
    return PARAMETER_SETS[set_name]()


@detect_app.command("stalks")
def detect_stalks_command(
    cloud: Annotated[Path, typer.Argument(help="stitched cloud (PLY, PCD or NPZ), metres")],
    json_out: Annotated[Path, typer.Option("--json", help="write the result JSON here")],
    up: Annotated[
        str | None, typer.Option(help="the cloud's rough vertical x,y,z (see the module doc)")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="StalkParams JSON (overrides --set)")
    ] = None,
    set_name: Annotated[
        str, typer.Option("--set", help="parameter set: default (improved) or published")
    ] = "default",
    levelled: Annotated[
        bool, typer.Option(help="the cloud already has ground z = 0 and +z up")
    ] = False,
) -> None:
    """Find the stalks of a stitched cloud; print a summary, write the result JSON."""
    p = load_stalk_params(set_name, params)
    up_vec = None if up is None else parse_vector(up, "--up")
    t0 = time.perf_counter()
    pc = read_cloud(cloud)
    load_s = time.perf_counter() - t0
    result = detect_stalks(pc, p, up=up_vec, levelled=levelled)
    result.timings_s = {"load": load_s, **result.timings_s}
    result.write(json_out)
    total = sum(result.timings_s.values())
    summary = {"stalks": len(result.stalks), "points": len(pc), "time_s": round(total, 3)}
    print(json.dumps({**summary, "json": str(json_out)}))


@bench_app.command("stalks")
def bench_stalks_command(
    scenes: Annotated[int, typer.Option(help="twin flash scenes (5-frame stitched clouds)")] = 20,
    first_seed: Annotated[
        int, typer.Option(help="seed of the first scene (tuning used 0-19; 100+ is held out)")
    ] = 100,
    scale: Annotated[
        float, typer.Option(help="image scale of the scenes' frames (0.5: ~550k points a frame)")
    ] = 0.5,
    row_length: Annotated[
        float, typer.Option(help="length of the twin row for continuous scoring, m (0: skip)")
    ] = 20.0,
    row_seed: Annotated[int, typer.Option(help="seed of the twin row")] = 200,
    row_scale: Annotated[
        float, typer.Option(help="image scale of the row's frames (smaller: faster to make)")
    ] = 0.25,
    sets: Annotated[str, typer.Option(help="comma-separated parameter sets")] = "published,default",
    stitch: Annotated[str, typer.Option(help="icp (from odometry) or poses (true)")] = "icp",
    rows: Annotated[str, typer.Option(help="imaged: far-row stalks optional; all")] = "imaged",
    window: Annotated[int, typer.Option(help="frames per stitched cloud along the row")] = 5,
    stride: Annotated[int, typer.Option(help="frames between row clouds")] = 2,
    cache: Annotated[
        Path | None, typer.Option(help="keep generated twin datasets here and reuse them")
    ] = None,
    thin_points: Annotated[
        int,
        typer.Option(
            help="also score and time the scenes' clouds thinned to this many points "
            "at random (the issue's ~800k-point clouds; 0: skip)"
        ),
    ] = 800_000,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write figures")] = None,
) -> None:
    """Discrete and continuous precision/recall/F1 of pipeline B on the twin, stage times."""
    names = [s.strip() for s in sets.split(",") if s.strip()]
    for n in names:
        if n not in PARAMETER_SETS:
            fail(f"unknown parameter set {n!r}; choose from {', '.join(PARAMETER_SETS)}")
    if stitch not in ("icp", "poses"):
        fail(f"--stitch must be icp or poses, got {stitch!r}")
    if rows not in ("imaged", "all"):
        fail(f"--rows must be imaged or all, got {rows!r}")
    if scenes < 0 or window < 1 or stride < 1 or thin_points < 0:
        fail("--scenes and --thin-points must be >= 0, --window and --stride >= 1")
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-") as tmp:
        root = cache if cache is not None else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        figures = _bench(root, names, scenes, first_seed, scale, row_length, row_seed,
                         row_scale, stitch, rows, window, stride, thin_points)  # fmt: skip
    if json_out is not None:
        with atomic_write(json_out, "w") as f:
            f.write(json.dumps(figures, indent=2))  # type: ignore[arg-type]


def _bench(
    root: Path,
    names: list[str],
    scenes: int,
    first_seed: int,
    scale: float,
    row_length: float,
    row_seed: int,
    row_scale: float,
    stitch: str,
    rows: str,
    window: int,
    stride: int,
    thin_points: int,
) -> dict[str, object]:
    figures: dict[str, object] = {}
    datasets = [scene_dataset(root, first_seed + i, scale=scale) for i in range(scenes)]
    row = row_dataset(root, row_seed, row_length, scale=row_scale) if row_length > 0 else None
    for name in names:
        p = PARAMETER_SETS[name]()
        out: dict[str, object] = {}
        for key, thin in [("discrete", None), ("discrete_thinned", thin_points or None)]:
            if not datasets or (key != "discrete" and thin is None):
                continue
            d = evaluate_discrete(datasets, p, stitch, rows, thin_points=thin)  # type: ignore[arg-type]
            times = d.median_timings()
            out[key] = {**d.scores.model_dump(), "scenes": len(datasets),
                        "median_points": statistics.median(d.points),
                        "median_times_s": times}  # fmt: skip
            label = "discrete" if thin is None else f"thin {thin // 1000}k"
            print(f"{name:9s} {label:10s} {_fmt(d.scores)}  scenes {len(datasets)}, median "
                  f"{statistics.median(d.points):,.0f} points")  # fmt: skip
            print(f"{'':9s} times (median s): " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                            times.items()))  # fmt: skip
        if row is not None:
            c = evaluate_row(row, p, window=window, stride=stride, stitching=stitch,  # type: ignore[arg-type]
                             rows=rows)  # type: ignore[arg-type]  # fmt: skip
            m = c.stalk_map
            out["continuous"] = {**c.scores.model_dump(), "clouds": c.clouds,
                                 "detections": c.detections, "row_length_m": row_length,
                                 "stalk_map": m.model_dump(exclude={"stalks"}),
                                 "truth_map": c.truth_map,
                                 "median_times_s": median_timings(c.timings_s)}  # fmt: skip
            diam = "n/a" if m.mean_diameter_m is None else f"{1000 * m.mean_diameter_m:.1f} mm"
            print(f"{name:9s} continuous {_fmt(c.scores)}  {c.clouds} clouds over "
                  f"{row_length:g} m; map: {m.count} stalks, {m.per_metre:.1f}/m, mean "
                  f"diameter {diam} (truth: {c.truth_map['count']:.0f}, "
                  f"{c.truth_map['per_metre']:.1f}/m, "
                  f"{1000 * c.truth_map['mean_diameter_m']:.1f} mm)")  # fmt: skip
        figures[name] = out
    return figures


def _fmt(s: Scores) -> str:
    return (f"P {s.precision:.3f} R {s.recall:.3f} F1 {s.f1:.3f} "
            f"(tp {s.tp}, fp {s.fp}, fn {s.fn})")  # fmt: skip
