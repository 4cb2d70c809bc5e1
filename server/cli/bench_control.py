"""``stalkbot bench control``: the controller's faults, loop periods and e-stop latency, idle and
under load, against issue 22's targets (the benchmark is :mod:`server.bench.control`; every
option's default comes from :class:`ControlBenchParams`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from server.bench.control import TARGETS, ControlBenchParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default


def bench_control(
    routines: Annotated[int, typer.Option(min=1, help="routines in each phase")] = default(
        ControlBenchParams, "routines"
    ),
    estops: Annotated[int, typer.Option(min=0, help="e-stops in each phase")] = default(
        ControlBenchParams, "estops"
    ),
    pollers: Annotated[int, typer.Option(min=0, help="state pollers under load")] = default(
        ControlBenchParams, "pollers"
    ),
    writers: Annotated[int, typer.Option(min=0, help="reading writers under load")] = default(
        ControlBenchParams, "writers"
    ),
    load: Annotated[bool, typer.Option(help="run the loaded phase too")] = default(
        ControlBenchParams, "load"
    ),
    cache: Annotated[
        Path | None, typer.Option(help="keep pipeline B's twin scene here between runs")
    ] = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write every figure as JSON here")
    ] = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Run routines idle and under load; print faults by kind, loop p50/p99/max, e-stop latency.

    Starts ``stalkbot serve`` with a temporary data folder; the load is state pollers, reading
    writers and a pipeline B run, from clients on this machine."""
    from server.bench.control import control_bench

    params = build_model(
        ControlBenchParams,
        "benchmark settings",
        routines=routines,
        estops=estops,
        pollers=pollers,
        writers=writers,
        load=load,
    )
    figures = control_bench(params, cache)
    for line in report(figures):
        print(line)
    if json_out is not None:
        json_out.write_text(json.dumps(figures, indent=2))
    keys = [f"{phase}.{k}" for phase in ("idle", "loaded")
            for k in ("loop.period_p99_ms", "estop_ms.p99")]  # fmt: skip
    record_run("control", params.model_dump(mode="json"), figures, keys, record=record,
               records_dir=records_dir)  # fmt: skip


def _verdict(ok: bool) -> str:
    return "meets" if ok else "MISSES"


def report(figures: dict[str, Any]) -> list[str]:
    """One line per figure of each phase, each with its target."""
    t = TARGETS
    lines = [f"control loop at real-time priority: {figures['realtime_priority']}"]
    for name in ("idle", "loaded"):
        phase = figures.get(name)
        if phase is None:
            continue
        faults = sum(phase["faults"].values())
        loop, es = phase["loop"], phase["estop_ms"]
        lines += [
            f"{name}: {phase['routines']} routines in {phase['seconds']:.0f} s, outcomes "
            f"{phase['outcomes']}",
            f"{name}: faults {faults} {phase['faults'] or ''} ({_verdict(faults <= t['faults'])} "
            f"{t['faults']})",
            f"{name}: loop period p50 {loop['period_p50_ms']:.2f} ms, p99 "
            f"{loop['period_p99_ms']:.2f} ms, max {loop['period_max_ms']:.2f} ms over "
            f"{loop['ticks']} periods, {loop['missed']} missed deadlines "
            f"({_verdict(loop['period_p99_ms'] <= t['period_p99_ms'])} p99 <= "
            f"{t['period_p99_ms']:g} ms)",
        ]
        if es["n"]:
            ok = es["p99"] <= t["estop_p99_ms"]
            lines.append(
                f"{name}: e-stop request to latched, safety path: p50 {es['p50']:.2f} ms, p99 "
                f"{es['p99']:.2f} ms, max {es['max']:.2f} ms of {es['n']} ({_verdict(ok)} p99 <= "
                f"{t['estop_p99_ms']:g} ms)"
            )
        if (api := phase["estop_api_ms"])["n"]:
            lines.append(
                f"{name}: e-stop request to latched, API route: p50 {api['p50']:.2f} ms, p99 "
                f"{api['p99']:.2f} ms, max {api['max']:.2f} ms of {api['n']}"
            )
        if "load" in phase:
            lines.append(f"{name}: load {json.dumps(phase['load'])}")
    return lines
