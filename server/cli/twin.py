"""``stalkbot twin generate`` and ``stalkbot twin info``: digital-twin sorghum datasets."""

import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.twin.cameras import PROFILES
from pipeline.twin.request import TwinRequest
from pipeline.twin.variants import DEFAULT_VARIANT, VARIANTS
from server.cli.common import default


def generate(
    out: Annotated[Path, typer.Argument(help="new (or empty) output directory")],
    profile: Annotated[str, typer.Option(help=f"camera: {', '.join(PROFILES)}")] = default(
        TwinRequest, "profile"
    ),
    seed: Annotated[int, typer.Option(help="random seed (>= 0); same seed, same files")] = default(
        TwinRequest, "seed"
    ),
    frames: Annotated[int, typer.Option(help="stereo frames, one every 0.1 m")] = default(
        TwinRequest, "frames"
    ),
    row_length: Annotated[
        float | None, typer.Option(help="row length in metres (default: just what the frames see)")
    ] = default(TwinRequest, "row_length_m"),
    scale: Annotated[
        float, typer.Option(help="image resolution / the camera's full, (0, 1]")
    ] = default(TwinRequest, "scale"),
    stereo: Annotated[
        bool, typer.Option(help="also reconstruct clouds by OpenCV stereo")
    ] = default(TwinRequest, "stereo"),
    first_frame_x: Annotated[
        float | None,
        typer.Option(
            help="where the first frame is along a --row-length row, m (default: where the "
            "frames see the most); captures of one field share its seed and row length"
        ),
    ] = None,
    variant: Annotated[
        str,
        typer.Option(
            help="the field's hard cases: "
            + "; ".join(f"{name}: {text}" for name, text in VARIANTS.items())
        ),
    ] = DEFAULT_VARIANT,
) -> None:
    """Render a twin row: stereo pairs, truth depth and labels, clouds, poses, odometry, truth."""
    from pipeline.twin.generate import generate_dataset
    from pipeline.twin.variants import variant_params

    params = variant_params(variant)
    start = time.perf_counter()
    ds = generate_dataset(
        out,
        profile,
        seed,
        frames,
        row_length,
        scale,
        stereo=stereo,
        params=params,
        first_frame_x_m=first_frame_x,
    )
    seconds = time.perf_counter() - start
    points = sum(len(f.cloud()) for f in ds.frames)
    seen = sum(1 for s in ds.truth.stalks if s.visible_points >= ds.truth.min_visible_points)
    print(
        f"{out}: {len(ds.frames)} frames ({ds.profile}, {ds.calibration.width}x"
        f"{ds.calibration.height}), {points} cloud points, {len(ds.truth.stalks)} stalks "
        f"({seen} visible), {seconds:.1f} s"
    )


def info(path: Annotated[Path, typer.Argument(help="dataset directory")]) -> None:
    """Print a dataset's manifest summary."""
    import numpy as np

    from pipeline.twin.dataset import load_dataset

    ds = load_dataset(path)
    m = ds.manifest
    print(f"format {m.format_version}, profile {m.profile}, seed {m.seed}")
    if m.calibration is not None:
        c = ds.calibration
        print(
            f"images {c.width}x{c.height} {'grey' if c.grayscale else 'colour'}, "
            f"f {c.K[0, 0]:.1f} px, baseline {c.baseline_m * 1000:.0f} mm, "
            f"clouds shrunk {m.cloud_downsample}x"
        )
    else:  # a lidar recording: clouds only
        source = (m.generator or {}).get("source", {})
        print(f"no stereo images; clouds in {m.sensor_frame!r} from {source.get('bag', '?')}")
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
