"""``stalkbot twin``: generate digital-twin sorghum datasets and summarise them."""

import json
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from pipeline.twin import PROFILES, generate_dataset, load_dataset
from pipeline.twin.quality import stereo_depth_error
from server.cli.app import bench_app, fail, twin_app


@twin_app.command("generate")
def generate(
    out: Annotated[Path, typer.Argument(help="new (or empty) output directory")],
    profile: Annotated[str, typer.Option(help=f"camera: {', '.join(PROFILES)}")] = "flash",
    seed: Annotated[int, typer.Option(help="random seed (>= 0); same seed, same files")] = 0,
    frames: Annotated[int, typer.Option(help="stereo frames, one every 0.1 m")] = 5,
    row_length: Annotated[
        float | None, typer.Option(help="row length in metres (default: just what the frames see)")
    ] = None,
    scale: Annotated[
        float, typer.Option(help="image resolution / the camera's full, (0, 1]")
    ] = 0.5,
    stereo: Annotated[bool, typer.Option(help="also reconstruct clouds by OpenCV stereo")] = True,
) -> None:
    """Render a twin row: stereo pairs, truth depth and labels, clouds, poses, odometry, truth."""
    if profile not in PROFILES:
        fail(f"unknown profile {profile!r}; use one of {', '.join(PROFILES)}")
    start = time.perf_counter()
    ds = generate_dataset(out, profile, seed, frames, row_length, scale, stereo=stereo)
    seconds = time.perf_counter() - start
    points = sum(len(f.cloud()) for f in ds.frames)
    seen = sum(1 for s in ds.truth.stalks if s.visible_points >= ds.truth.min_visible_points)
    print(
        f"{out}: {len(ds.frames)} frames ({ds.profile}, {ds.calibration.width}x"
        f"{ds.calibration.height}), {points} cloud points, {len(ds.truth.stalks)} stalks "
        f"({seen} visible), {seconds:.1f} s"
    )


@twin_app.command("info")
def info(path: Annotated[Path, typer.Argument(help="dataset directory")]) -> None:
    """Print a dataset's manifest summary."""
    ds = load_dataset(path)
    m = ds.manifest
    c = ds.calibration
    print(f"format {m.format_version}, profile {m.profile}, seed {m.seed}")
    print(
        f"images {c.width}x{c.height} {'grey' if c.grayscale else 'colour'}, "
        f"f {c.K[0, 0]:.1f} px, baseline {c.baseline_m * 1000:.0f} mm, "
        f"clouds shrunk {m.cloud_downsample}x"
    )
    xs = [f.pose[0, 3] for f in ds.frames]
    drift = [
        np.linalg.norm(f.pose[:3, 3] - f.odometry[:3, 3])
        for f in ds.frames
        if f.odometry is not None
    ]
    print(
        f"{len(ds.frames)} frames, x {min(xs):.2f}..{max(xs):.2f} m"
        + (f", odometry drift up to {max(drift) * 1000:.1f} mm" if drift else "")
        + (", stereo clouds" if ds.frames[0].entry.stereo_cloud else "")
    )
    if m.truth is not None:
        t = ds.truth
        seen = sum(1 for s in t.stalks if s.visible_points >= t.min_visible_points)
        window = f", window {t.window_m[0]:.2f}..{t.window_m[1]:.2f} m" if t.window_m else ""
        print(
            f"truth: {len(t.stalks)} stalks, {seen} with >= {t.min_visible_points} points{window}"
        )


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@bench_app.command("twin")
def bench_twin(
    profile: Annotated[str, typer.Option(help=f"camera: {', '.join(PROFILES)}")] = "flash",
    scale: Annotated[float, typer.Option(help="image resolution / the camera's full")] = 0.5,
    frames: Annotated[int, typer.Option(help="frames per dataset")] = 5,
    runs: Annotated[int, typer.Option(help="generations to take the median of")] = 3,
    seed: Annotated[int, typer.Option(help="seed of the first run (then +1, +2, ...)")] = 1,
    stereo: Annotated[bool, typer.Option(help="include OpenCV stereo clouds")] = True,
) -> None:
    """Time twin generation (median of runs), dataset size, and stereo depth error on stalks."""
    if profile not in PROFILES:
        fail(f"unknown profile {profile!r}; use one of {', '.join(PROFILES)}")
    if runs < 1:
        fail(f"runs must be at least 1, got {runs}")
    wall, cpu, size, errors = [], [], [], []
    for r in range(runs):
        with tempfile.TemporaryDirectory(prefix="stalkbot-bench-twin-") as tmp:
            out = Path(tmp) / "ds"
            t0, c0 = time.perf_counter(), _cpu_s()
            ds = generate_dataset(out, profile, seed + r, frames, None, scale, stereo=stereo)
            wall.append(time.perf_counter() - t0)
            cpu.append(_cpu_s() - c0)
            size.append(sum(p.stat().st_size for p in out.rglob("*") if p.is_file()))
            if stereo:
                errors.append(stereo_depth_error(ds, 0).median_rel)
    figures = {
        "profile": profile,
        "scale": scale,
        "frames": frames,
        "runs": runs,
        "image": f"{ds.calibration.width}x{ds.calibration.height}",
        "wall_s_median": round(statistics.median(wall), 2),
        "cpu_s_median": round(statistics.median(cpu), 2),
        "size_mb_median": round(statistics.median(size) / 1e6, 1),
        "stereo_median_rel_depth_error_on_stalks": (
            round(statistics.median(errors), 5) if errors else None
        ),
    }
    print(json.dumps(figures))
