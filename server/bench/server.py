"""``stalkbot bench server``: a real ``stalkbot serve`` process measured from outside, against the
targets of issue 12.

:func:`serve` starts ``stalkbot serve`` on a free port of 127.0.0.1 with a data directory of its
own, in a session of its own, and times it from the process start to the first 200 on
``/api/health``; the tests use it too (a server killed mid-job, the start-up time).
:func:`server_bench` then measures, as clients on the same machine would see it:

- ``GET /api/robot/state`` latency (p50, p99) with ``state_clients`` concurrent keep-alive
  clients (asyncio, one connection each, :class:`RawHttp`), each polling at
  ``state_rate_hz`` as a console does, then each asking as fast as it is answered (the
  server's throughput; latency there is mostly the queue of the other clients' requests);
- the state WebSocket's message rate per client with ``ws_clients`` clients;
- reading inserts per second on SQLite, one client after the other and ``reading_clients`` at
  once (on PostgreSQL too with ``database_url``: a second server on that database);
- a detection run on a cloud of ``cloud_points`` points: the job's time from created to finished
  minus the pipeline's own ``timings_s`` (its cloud loading included), the first run (the worker
  processes start and import the pipelines) and the next ones apart.

The cloud is a twin flash scene (5 frames stitched from odometry, as ``bench stalks`` makes
them) thinned at random to ``cloud_points``, or a cloud file given as ``cloud``. The machine's
load average is reported with the figures: the clients share the machine with the server.
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import tempfile
import time
import uuid
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import httpx
from pydantic import BaseModel, ConfigDict, Field

from pipeline.errors import StalkbotError
from server.bench.serving import RawHttp, Served, add_user, percentile, serve

TARGETS = {
    "health_s": 3.0,
    "state_p99_ms": 20.0,
    "ws_hz": 50.0,
    "readings_per_s": 500.0,
    "run_overhead_s": 0.3,
}
"""Issue 12's targets: first /api/health within 3 s; state p99 < 20 ms with 50 clients; 50 Hz
to each of 10 WebSocket clients; >= 500 reading inserts/s on SQLite; a run adds < 0.3 s."""


class ServerBenchParams(BaseModel):
    """What ``bench server`` runs (module docstring); the defaults are issue 12's load."""

    model_config = ConfigDict(extra="forbid")

    state_clients: int = Field(50, ge=1, description="concurrent GET /api/robot/state clients")
    state_requests: int = Field(5000, ge=1, description="state requests in all")
    state_rate_hz: float = Field(
        10.0, gt=0.0, le=100.0, description="each state client's poll rate (a console's)"
    )
    ws_clients: int = Field(10, ge=0, description="state WebSocket clients (0: skip)")
    ws_duration_s: float = Field(5.0, gt=0.0, description="how long they listen (s)")
    ws_rate_hz: float = Field(50.0, ge=1.0, le=50.0, description="the rate they ask for")
    sequential_readings: int = Field(1000, ge=0, description="readings POSTed one by one")
    reading_clients: int = Field(10, ge=1, description="clients POSTing readings at once")
    readings_per_client: int = Field(100, ge=0, description="readings each of them POSTs")
    cloud_points: int = Field(800_000, ge=0, description="detection run's cloud (0: skip)")
    cloud: Path | None = Field(None, description="a cloud file instead of the twin scene")
    cloud_seed: int = Field(0, ge=0, description="twin flash scene seed")
    cloud_scale: float = Field(0.5, gt=0.0, le=1.0, description="twin image scale")
    pipeline: Literal["stalks", "cylinder", "grasp"] = "stalks"
    warm_runs: int = Field(2, ge=0, description="runs after the first (median reported)")
    database_url: str | None = Field(None, description="also insert readings on this database")
    startup_timeout_s: float = Field(120.0, gt=0.0)


async def _state_latencies(
    url: str, token: str, clients: int, requests: int, rate_hz: float | None
) -> dict[str, Any]:
    """``clients`` clients GET the state, each one request after the other (``rate_hz`` None:
    as fast as the server answers, so latency is queueing) or at ``rate_hz`` each, as consoles
    poll (latency is then counted from when the request was due, so a late send counts)."""
    per_client = [requests // clients + (i < requests % clients) for i in range(clients)]
    latencies: list[float] = []

    async def client(i: int, n: int) -> None:
        async with RawHttp(url, token) as http:
            await http.request("GET", "/api/robot/state")  # connected: keep-alive latencies
            await ready.wait()
            period = 0.0 if rate_hz is None else 1.0 / rate_hz
            due = time.perf_counter() + period * i / clients  # the clients spread over a period
            for _ in range(n):
                if period:
                    await asyncio.sleep(max(0.0, due - time.perf_counter()))
                t0 = due if period else time.perf_counter()
                code, body = await http.request("GET", "/api/robot/state")
                latencies.append(time.perf_counter() - t0)
                if code != 200:
                    raise StalkbotError(f"GET /api/robot/state: {code} {body[:200]!r}")
                due += period

    ready = asyncio.Event()
    tasks = [asyncio.create_task(client(i, n)) for i, n in enumerate(per_client)]
    await asyncio.sleep(0.5)
    t0 = time.perf_counter()
    ready.set()
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - t0
    return {
        "clients": clients,
        "rate_hz_each": rate_hz,
        "requests": len(latencies),
        "p50_ms": 1000 * percentile(latencies, 0.50),
        "p99_ms": 1000 * percentile(latencies, 0.99),
        "max_ms": 1000 * max(latencies),
        "per_s": len(latencies) / elapsed,
    }


async def _websocket_rates(
    url: str, token: str, clients: int, duration_s: float, rate_hz: float
) -> dict[str, Any]:
    from websockets.asyncio.client import connect

    ws_url = url.replace("http://", "ws://") + f"/api/robot/ws?token={token}&rate_hz={rate_hz:g}"

    async def client() -> float:
        async with connect(ws_url) as ws:
            await ws.recv()
            count, t0 = 0, time.perf_counter()
            while (elapsed := time.perf_counter() - t0) < duration_s:
                try:
                    await asyncio.wait_for(ws.recv(), timeout=duration_s - elapsed)
                except TimeoutError:
                    break
                count += 1
            return count / (time.perf_counter() - t0)

    rates = await asyncio.gather(*(client() for _ in range(clients)))
    return {
        "clients": clients,
        "asked_hz": rate_hz,
        "duration_s": duration_s,
        "min_hz": min(rates),
        "mean_hz": statistics.fmean(rates),
        "per_client_hz": [round(r, 1) for r in rates],
    }


async def _post_readings(
    url: str, token: str, plot_id: int, clients: int, each: int, tag: str
) -> float:
    """``clients`` clients POST ``each`` readings at once (each client one after the other);
    readings stored per second."""

    async def client(i: int) -> None:
        async with RawHttp(url, token) as http:
            for j in range(each):
                body = {"plot_id": plot_id, "force_n": 70.0, "request_id": f"{tag}-{i}-{j}"}
                code, text = await http.request("POST", "/api/readings", json.dumps(body).encode())
                if code != 201:
                    raise StalkbotError(f"POST /api/readings: {code} {text[:200]!r}")

    t0 = time.perf_counter()
    await asyncio.gather(*(client(i) for i in range(clients)))
    return clients * each / (time.perf_counter() - t0)


def reading_inserts(served: Served, token: str, params: ServerBenchParams) -> dict[str, Any]:
    """Reading inserts per second: one client, then ``reading_clients`` at once."""
    tag = uuid.uuid4().hex[:8]
    with httpx.Client(base_url=served.url, headers=served.headers(token), timeout=60) as http:
        r = http.post("/api/plots", json={"row": f"bench-{tag}", "plot": "1"})
        if r.status_code != 201:
            raise StalkbotError(f"POST /api/plots: {r.status_code} {r.text}")
        plot_id = r.json()["id"]
        n = params.sequential_readings
        sequential = None
        if n:
            sequential = asyncio.run(_post_readings(served.url, token, plot_id, 1, n, f"s{tag}"))
    concurrent = None
    if params.readings_per_client:
        concurrent = asyncio.run(
            _post_readings(
                served.url,
                token,
                plot_id,
                params.reading_clients,
                params.readings_per_client,
                f"c{tag}",
            )
        )
    return {
        "sequential": n,
        "sequential_per_s": sequential,
        "clients": params.reading_clients,
        "concurrent": params.reading_clients * params.readings_per_client,
        "concurrent_per_s": concurrent,
    }


def bench_cloud(params: ServerBenchParams, work: Path, cache: Path | None) -> Path:
    """The detection run's cloud: ``params.cloud`` or a stitched twin flash scene, thinned at
    random to ``cloud_points`` (colour kept), as a binary PLY in ``work``."""
    from pipeline.cloud import read_cloud, write_cloud
    from pipeline.stalks.bench import scene_dataset, stitched_cloud, thinned

    if params.cloud is not None:
        cloud = read_cloud(params.cloud)
    else:
        root = cache or work
        root.mkdir(parents=True, exist_ok=True)
        ds = scene_dataset(root, params.cloud_seed, scale=params.cloud_scale)
        cloud = stitched_cloud(ds.frames)[0]
    cloud = thinned(cloud, params.cloud_points)
    work.mkdir(parents=True, exist_ok=True)
    return write_cloud(cloud, work / f"bench_{len(cloud)}.ply")


def _time(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def detection_overhead(
    served: Served, token: str, cloud_path: Path, params: ServerBenchParams
) -> dict[str, Any]:
    """Upload the cloud, run the pipeline ``1 + warm_runs`` times; each run's job time
    (created to finished), the pipeline's own time (its ``timings_s`` summed) and the
    difference."""
    runs = []
    with httpx.Client(base_url=served.url, headers=served.headers(token), timeout=600) as http:
        with cloud_path.open("rb") as f:
            r = http.post("/api/clouds", files={"file": (cloud_path.name, f)})
        if r.status_code != 201:
            raise StalkbotError(f"POST /api/clouds: {r.status_code} {r.text}")
        cloud = r.json()
        for _ in range(1 + params.warm_runs):
            body = {"cloud_id": cloud["id"], "pipeline": params.pipeline, "up": [0, -1, 0]}
            r = http.post("/api/runs", json=body)
            if r.status_code != 202:
                raise StalkbotError(f"POST /api/runs: {r.status_code} {r.text}")
            run_id = r.json()["id"]
            while (job := http.get(f"/api/jobs/{run_id}").json())["status"] in (
                "queued",
                "running",
            ):
                time.sleep(0.01)
            if job["status"] != "done":
                raise StalkbotError(f"run {run_id} {job['status']}: {job['error']}")
            run = http.get(f"/api/runs/{run_id}").json()
            job_s = (_time(job["finished_at"]) - _time(job["created_at"])).total_seconds()
            own_s = sum(run["timings_s"].values())
            runs.append({"job_s": job_s, "pipeline_s": own_s, "overhead_s": job_s - own_s})
    warm = runs[1:]
    return {
        "points": cloud["points"],
        "pipeline": params.pipeline,
        "first": runs[0],
        "warm": None
        if not warm
        else {
            k: statistics.median(r[k] for r in warm) for k in ("job_s", "pipeline_s", "overhead_s")
        },
        "runs": runs,
    }


def server_bench(params: ServerBenchParams, cache: Path | None = None) -> dict[str, Any]:
    """Every figure of the module docstring, as plain data."""
    figures: dict[str, Any] = {"targets": TARGETS}
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-server-") as tmp:
        work = Path(tmp)
        cloud_path = None
        if params.cloud_points:  # before the server starts: the twin is not what is measured
            cloud_path = bench_cloud(params, work / "cloud", cache)
        with serve(work / "sqlite", timeout_s=params.startup_timeout_s) as served:
            if served.token is None:
                raise StalkbotError("stalkbot serve printed no token on its first start")
            token = served.token
            figures["startup_s"] = served.startup_s
            figures["state"] = asyncio.run(
                _state_latencies(
                    served.url,
                    token,
                    params.state_clients,
                    params.state_requests,
                    params.state_rate_hz,
                )
            )
            figures["state_saturated"] = asyncio.run(
                _state_latencies(
                    served.url, token, params.state_clients, params.state_requests, None
                )
            )
            if params.ws_clients:
                figures["websocket"] = asyncio.run(
                    _websocket_rates(
                        served.url,
                        token,
                        params.ws_clients,
                        params.ws_duration_s,
                        params.ws_rate_hz,
                    )
                )
            figures["readings"] = {"sqlite": reading_inserts(served, token, params)}
            if cloud_path is not None:
                figures["detection"] = detection_overhead(served, token, cloud_path, params)
        if params.database_url:
            data = work / "postgresql"
            token = add_user(data, f"bench-{uuid.uuid4().hex[:8]}", "operator", params.database_url)
            with serve(data, database_url=params.database_url) as served:
                figures["readings"]["postgresql"] = reading_inserts(served, token, params)
    figures["load_average"] = list(os.getloadavg())
    return figures
