"""``stalkbot map``: the stalk map of a row from its datasets (:mod:`pipeline.stalks.rowmap`).

The datasets are given in order along the row (one drive, or captures at successive places of
one field); pipeline B's continuous mode tracks their stalks in the world frame of their
poses. ``--out`` gets the per-stalk table (CSV), ``--plot`` the PNG (positions and diameters
along the row over the counts per metre), ``--json`` the whole map (stalks, bins, gaps,
summary); stdout gets the summary as one line of JSON. Every output is checked writable before
the work starts and written whole, and if one cannot be written the others are removed again:
no half of a result is left behind.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Annotated, Literal

import typer

from pipeline.stalks.params import RowMapParams
from server.cli.common import build_model, default, fail


def _writable(path: Path, option: str) -> None:
    parent = path.resolve().parent
    if not parent.is_dir():
        fail(f"{option} {path}: directory {parent} does not exist")
    if path.is_dir():
        fail(f"{option} {path}: is a directory; give a file name")


def map_row(
    datasets: Annotated[
        list[Path], typer.Argument(help="dataset folders of one row, in order along it")
    ],
    out: Annotated[Path, typer.Option("--out", help="write the per-stalk table (CSV) here")],
    plot: Annotated[Path | None, typer.Option(help="write the map's plot (PNG) here")] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the whole map (JSON) here")
    ] = None,
    set_name: Annotated[
        str | None, typer.Option("--set", help="pipeline B parameter set (default: detect's)")
    ] = default(RowMapParams, "stalk_set"),
    stitch: Annotated[
        Literal["icp", "poses"],
        typer.Option(help="stitch each window by ICP from odometry, or by the poses"),
    ] = default(RowMapParams, "stitch"),
    window: Annotated[int, typer.Option(help="frames per stitched cloud")] = default(
        RowMapParams, "window"
    ),
    stride: Annotated[int, typer.Option(help="frames between stitched clouds")] = default(
        RowMapParams, "stride"
    ),
    bin_m: Annotated[float, typer.Option(help="bin of the counts per metre, m")] = default(
        RowMapParams, "bin_m"
    ),
    min_gap_m: Annotated[
        float, typer.Option(help="least spacing of consecutive stalks reported as a gap, m")
    ] = default(RowMapParams, "min_gap_m"),
    row_halfwidth_m: Annotated[
        float, typer.Option(help="half-width of the imaged row about its median stalk, m")
    ] = default(RowMapParams, "row_halfwidth_m"),
) -> None:
    """Map a row's stalks from its datasets: positions, diameters, counts per metre, gaps."""
    from pipeline.stalks.rowmap import csv_text, row_map
    from pipeline.twin.dataset import load_dataset

    params = build_model(
        RowMapParams, "row map parameters", stalk_set=set_name, stitch=stitch, window=window,
        stride=stride, bin_m=bin_m, min_gap_m=min_gap_m, row_halfwidth_m=row_halfwidth_m,
    )  # fmt: skip
    outputs = {"--out": out, "--plot": plot, "--json": json_out}
    given = {k: p for k, p in outputs.items() if p is not None}
    for option, path in given.items():
        _writable(path, option)
    if len({p.resolve() for p in given.values()}) < len(given):
        fail("--out, --plot and --json must name different files")
    loaded = [load_dataset(d) for d in datasets]
    m = row_map(loaded, params)
    for w in m.warnings:
        warnings.warn(w, stacklevel=1)
    contents: dict[Path, bytes] = {out: csv_text(m).encode()}
    if plot is not None:
        from pipeline.stalks.rowmap_plot import plot_png

        contents[plot] = plot_png(m)
    if json_out is not None:
        contents[json_out] = m.model_dump_json(indent=1).encode()
    _write_all(contents)
    files = {k.lstrip("-"): str(p) for k, p in given.items()}
    print(json.dumps({**m.summary(), **files}))


def _write_all(contents: dict[Path, bytes]) -> None:
    """Write every file atomically; if one fails, remove those already written."""
    from pipeline.cloud import atomic_write

    done: list[Path] = []
    try:
        for path, data in contents.items():
            with atomic_write(path) as f:
                f.write(data)
            done.append(path)
    except BaseException:
        for path in done:
            path.unlink(missing_ok=True)
        raise
