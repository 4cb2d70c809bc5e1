"""``stalkbot bench console``: the console's figures against issue 13's targets (the benchmark
itself is :mod:`server.bench.console`; every option's default comes from
:class:`ConsoleBenchParams`)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from server.bench.console import TARGETS, ConsoleBenchParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default


def bench_console(
    loads: Annotated[int, typer.Option(min=1, help="fresh page loads timed for first paint")] = (
        default(ConsoleBenchParams, "loads")
    ),
    estops: Annotated[int, typer.Option(min=1, help="e-stops timed (each reset after)")] = (
        default(ConsoleBenchParams, "estops")
    ),
    cloud_points: Annotated[
        int,
        typer.Option(
            min=0, help="points of the cloud the 3-D view shows during the e-stops (0: none)"
        ),
    ] = default(ConsoleBenchParams, "cloud_points"),
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time the console in headless Chromium: first paint, robot panel rate, e-stop, 3-D view.

    Starts ``stalkbot serve`` with a temporary data folder and drives Debian's chromium
    (software WebGL) through Playwright, as an operator's browser on the same machine; the
    e-stops are clicked with the 3-D view drawing the cloud."""
    from server.bench.console import console_bench

    params = build_model(
        ConsoleBenchParams,
        "benchmark settings",
        loads=loads,
        estops=estops,
        cloud_points=cloud_points,
    )
    figures = console_bench(params)
    for line in report(figures):
        print(line)
    record_run("console", params.model_dump(mode="json"), figures,
               ["first_paint_s.median", "robot_hz", "estop_s.p99", "cloud.show_s"],
               record=record, records_dir=records_dir)  # fmt: skip


def _verdict(ok: bool) -> str:
    return "meets" if ok else "MISSES"


def report(figures: dict[str, Any]) -> list[str]:
    """One line per figure, each with its target."""
    t = TARGETS
    fp, es, c = figures["first_paint_s"], figures["estop_s"], figures.get("cloud")
    lines = [
        f"first paint: median {fp['median']:.3f} s of {len(fp['all'])} fresh loads "
        f"({_verdict(fp['median'] < t['first_paint_s'])} < {t['first_paint_s']:g} s)",
        f"robot panel: {figures['robot_hz']:.1f} updates/s "
        f"({_verdict(figures['robot_hz'] >= t['robot_hz'])} >= {t['robot_hz']:g} Hz)",
    ]
    if c is not None:
        lines.append(
            f"3-D view: a {c['points']:,}-point cloud shown ({c['shown_points']:,} sent) in "
            f"{c['show_s']:.2f} s ({_verdict(c['show_s'] < t['cloud_shown_s'])} < "
            f"{t['cloud_shown_s']:g} s), drawn {c['drawn_s']:.1f} s after the request"
            + ("" if c["isolated"] else "; the view shares the console's process")
        )
    where = "the Robot page" if c is None else f"the 3-D view drawing {c['shown_points']:,} points"
    tries = ", ".join(f"{1000 * x:.0f}" for x in es["all"])
    lines.append(
        f"e-stop click to latched, on {where}: p50 {1000 * es['p50']:.0f} ms, p99 "
        f"{1000 * es['p99']:.0f} ms, max {1000 * es['max']:.0f} ms of {len(es['all'])} "
        f"({tries} ms) ({_verdict(es['p99'] < t['estop_p99_s'])} < "
        f"{1000 * t['estop_p99_s']:g} ms at p99)"
    )
    return lines
