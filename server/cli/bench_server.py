"""``stalkbot bench server``: the server's figures against issue 12's targets (the benchmark itself
is :mod:`server.bench.server`; every option's default comes from :class:`ServerBenchParams`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from server.bench.records import RECORDS_DIR
from server.bench.server import TARGETS, ServerBenchParams
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default

JsonOut = Annotated[Path | None, typer.Option("--json", help="also write the figures as JSON")]


def bench_server(
    state_clients: Annotated[
        int, typer.Option(min=1, help="concurrent GET /api/robot/state clients")
    ] = default(ServerBenchParams, "state_clients"),
    state_requests: Annotated[
        int, typer.Option(min=1, help="state requests in all, spread over the clients")
    ] = default(ServerBenchParams, "state_requests"),
    state_rate: Annotated[
        float, typer.Option(min=0.001, help="each state client's poll rate (Hz), as consoles")
    ] = default(ServerBenchParams, "state_rate_hz"),
    ws_clients: Annotated[
        int, typer.Option(min=0, help="state WebSocket clients (0: skip)")
    ] = default(ServerBenchParams, "ws_clients"),
    ws_seconds: Annotated[
        float, typer.Option(help="how long the WebSocket clients listen (s)")
    ] = default(ServerBenchParams, "ws_duration_s"),
    readings: Annotated[
        int, typer.Option(min=0, help="readings POSTed one after the other")
    ] = default(ServerBenchParams, "sequential_readings"),
    reading_clients: Annotated[
        int, typer.Option(min=1, help="clients POSTing readings at once")
    ] = default(ServerBenchParams, "reading_clients"),
    readings_per_client: Annotated[
        int, typer.Option(min=0, help="readings each of those clients POSTs")
    ] = default(ServerBenchParams, "readings_per_client"),
    cloud_points: Annotated[
        int,
        typer.Option(
            min=0, help="points of the detection run's cloud, thinned at random (0: no run)"
        ),
    ] = default(ServerBenchParams, "cloud_points"),
    cloud: Annotated[
        Path | None,
        typer.Option(help="run on this cloud file (camera frame) instead of a twin flash scene"),
    ] = None,
    pipeline: Annotated[str, typer.Option(help="the run's pipeline: stalks, cylinder, grasp")] = (
        default(ServerBenchParams, "pipeline")
    ),
    warm_runs: Annotated[
        int, typer.Option(min=0, help="runs after the first (their median is reported)")
    ] = default(ServerBenchParams, "warm_runs"),
    database_url: Annotated[
        str | None,
        typer.Option(
            help="also time reading inserts on this database (e.g. postgresql+psycopg://...); "
            "the benchmark adds a user, a plot and readings to it"
        ),
    ] = None,
    cache: Annotated[
        Path | None, typer.Option(help="keep the generated twin scene here and reuse it")
    ] = None,
    json_out: JsonOut = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time a real stalkbot serve: start-up, state under load, WebSocket rate, inserts, a run.

    Starts ``stalkbot serve`` on a free port with a temporary data folder (SQLite), measures as
    local clients, and prints each figure beside its target (issue 12). The run's cloud is a
    twin flash scene stitched from odometry and thinned to --cloud-points (generating it takes
    a while; --cache keeps it), or --cloud."""
    import json

    from pipeline.cloud import atomic_write
    from server.bench.server import server_bench

    params = build_model(
        ServerBenchParams,
        "benchmark settings",
        state_clients=state_clients,
        state_requests=state_requests,
        state_rate_hz=state_rate,
        ws_clients=ws_clients,
        ws_duration_s=ws_seconds,
        sequential_readings=readings,
        reading_clients=reading_clients,
        readings_per_client=readings_per_client,
        cloud_points=cloud_points,
        cloud=cloud,
        pipeline=pipeline,
        warm_runs=warm_runs,
        database_url=database_url,
    )
    figures = server_bench(params, cache)
    for line in report(figures):
        print(line)
    if json_out is not None:
        with atomic_write(json_out, "w") as f:
            f.write(json.dumps(figures, indent=2))  # type: ignore[arg-type]
    # A database URL may hold a password: the record names only its kind.
    parameters = {
        **params.model_dump(mode="json", exclude={"database_url"}),
        "database": None if database_url is None else database_url.split(":")[0],
    }
    record_run("server", parameters, figures,
               ["startup_s", "state.p99_ms", "state_saturated.per_s", "websocket.min_hz",
                "readings.sqlite.concurrent_per_s", "detection.warm.overhead_s"],
               record=record, records_dir=records_dir)  # fmt: skip


def _verdict(ok: bool) -> str:
    return "meets" if ok else "MISSES"


def report(figures: dict[str, Any]) -> list[str]:
    """The printout: one line per figure, each with its target."""
    t = TARGETS
    lines = []
    s = figures["startup_s"]
    lines.append(
        f"start-up: first /api/health 200 after {s:.2f} s "
        f"({_verdict(s < t['health_s'])} < {t['health_s']:g} s)"
    )
    st = figures["state"]
    lines.append(
        f"GET /api/robot/state, {st['clients']} clients polling at {st['rate_hz_each']:g} Hz "
        f"each, {st['requests']} requests: p50 {st['p50_ms']:.1f} ms, p99 "
        f"{st['p99_ms']:.1f} ms, max {st['max_ms']:.1f} ms, {st['per_s']:.0f}/s "
        f"({_verdict(st['p99_ms'] < t['state_p99_ms'])} p99 < {t['state_p99_ms']:g} ms)"
    )
    sat = figures["state_saturated"]
    lines.append(
        f"GET /api/robot/state, {sat['clients']} clients each asking as soon as answered: "
        f"{sat['per_s']:.0f}/s, p50 {sat['p50_ms']:.1f} ms, p99 {sat['p99_ms']:.1f} ms (the "
        "server's throughput; the latency is the queue of the other clients' requests)"
    )
    if (ws := figures.get("websocket")) is not None:
        lines.append(
            f"state WebSocket, {ws['clients']} clients asking {ws['asked_hz']:g} Hz for "
            f"{ws['duration_s']:g} s: min {ws['min_hz']:.1f} Hz, mean {ws['mean_hz']:.1f} Hz "
            f"({_verdict(ws['min_hz'] >= 0.95 * t['ws_hz'])} {t['ws_hz']:g} Hz each, 5 % slack)"
        )
    for db, r in figures["readings"].items():
        parts = []
        if r["sequential_per_s"] is not None:
            parts.append(f"{r['sequential_per_s']:.0f}/s one client ({r['sequential']})")
        if r["concurrent_per_s"] is not None:
            parts.append(
                f"{r['concurrent_per_s']:.0f}/s from {r['clients']} clients ({r['concurrent']})"
            )
        best = max([v for v in (r["sequential_per_s"], r["concurrent_per_s"]) if v] or [0.0])
        verdict = (
            f" ({_verdict(best >= t['readings_per_s'])} >= {t['readings_per_s']:g}/s)"
            if db == "sqlite"
            else ""
        )
        lines.append(f"reading inserts on {db}: {', '.join(parts)}{verdict}")
    if (d := figures.get("detection")) is not None:
        first, warm = d["first"], d["warm"]
        line = (
            f"{d['pipeline']} run on {d['points']:,} points: first run {first['job_s']:.2f} s "
            f"for {first['pipeline_s']:.2f} s of pipeline (+{first['overhead_s']:.2f} s, the "
            "workers start)"
        )
        if warm is not None:
            ok = warm["overhead_s"] < t["run_overhead_s"]
            line += (
                f"; then {warm['job_s']:.2f} s for {warm['pipeline_s']:.2f} s "
                f"(+{warm['overhead_s']:.3f} s, {_verdict(ok)} < {t['run_overhead_s']:g} s)"
            )
        lines.append(line)
    load = figures["load_average"]
    lines.append(
        f"load average (1, 5, 15 min) at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    return lines
