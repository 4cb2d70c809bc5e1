"""``stalkbot bench control``: the robot's controller measured through a real ``stalkbot serve``,
idle and under load, against issue 22's targets.

Each phase runs ``routines`` penetrometer routines one after the other at a fixed target in the
robot frame (``POST /api/robot/measure``), with an operator's heartbeat posted every
``heartbeat_s`` as the console does, and ``estops`` e-stops spread between them (each reset
after). Measured:

- faults by kind (the supervisor's fault events in the event log during the phase, and the
  routines that ended ``fault``), which should be none;
- the control loop's period p50 / p99 / max over the phase (the controller's histograms at its
  start and end, ``GET /api/robot/loop``);
- e-stop latency: from just before the request is sent to when the controller latched it (its
  ``latched_at_s``, the machine's monotonic clock, which this process shares), through the
  safety path (``POST {safety}/estop``, the console's first path) and, for comparison, through
  the API's route (``POST /api/robot/estop``), the two taking turns.

The heartbeats go to the safety path, as the console sends them.

The loaded phase adds ``pollers`` clients polling ``GET /api/robot/state`` at ``poll_hz`` each,
``writers`` clients posting readings at ``write_hz`` each, and one pipeline B run at all times
(a stitched twin flash cloud of ``cloud_points`` points, run again as each run ends). The load
clients run in a process of their own at nice 10: they stand for browsers and tablets on other
machines, and should not take the server's CPU on this one as they would not in the field.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing
import os
import statistics
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
from pydantic import BaseModel, ConfigDict, Field

from hardware.faults import SUPERVISOR_FAULTS
from pipeline.errors import StalkbotError
from server.bench.serving import RawHttp, Served, percentile, serve

TARGETS = {"faults": 0, "period_p99_ms": 5.0, "estop_p99_ms": 10.0}
"""Issue 22: no comm or heartbeat fault in 200 routines idle and 200 under load, the loop's
period p99 within 1 ms of 4 ms, e-stop request to latched within 10 ms (p99) under load."""


class ControlBenchParams(BaseModel):
    """What ``bench control`` runs (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    routines: int = Field(200, ge=1, description="routines in each phase")
    estops: int = Field(50, ge=0, description="e-stops in each phase, between routines")
    target_m: tuple[float, float, float] = Field(
        (0.0, 0.42, 0.6), description="the routines' target, robot frame"
    )
    heartbeat_s: float = Field(0.1, gt=0.0, le=0.4)
    pollers: int = Field(50, ge=0)
    poll_hz: float = Field(10.0, gt=0.0)
    writers: int = Field(10, ge=0)
    write_hz: float = Field(10.0, gt=0.0)
    cloud_points: int = Field(1_000_000, ge=10_000, description="pipeline B's cloud under load")
    load: bool = Field(True, description="run the loaded phase after the idle one")


def control_bench(params: ControlBenchParams, cache: Path | None = None) -> dict[str, Any]:
    """Every figure of the module docstring, as plain data."""
    figures: dict[str, Any] = {"targets": TARGETS, "params": params.model_dump()}
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-control-") as tmp:
        work = Path(tmp)
        with serve(work / "data") as served:
            if served.token is None:
                raise StalkbotError("stalkbot serve printed no token on its first start")
            with httpx.Client(base_url=served.url, headers=served.headers(), timeout=60) as http:
                figures["realtime_priority"] = http.get("/api/robot/state").json()["loop"][
                    "realtime_priority"
                ]
                safety = http.get("/api/robot/safety").json()["url"]
                if safety is None:
                    raise StalkbotError("the server's safety path is not running")
                with Heartbeats(served, safety, params.heartbeat_s):
                    figures["idle"] = _phase(http, safety, params)
                    if params.load:
                        cloud_id = _upload_cloud(http, params, work, cache)
                        plot = http.post("/api/plots", json={"row": "bench", "plot": "control"})
                        if plot.status_code != 201:
                            raise StalkbotError(f"POST /api/plots: {plot.status_code} {plot.text}")
                        with Load(served, params, cloud_id, int(plot.json()["id"])) as load:
                            figures["loaded"] = _phase(http, safety, params)
                        figures["loaded"]["load"] = load.figures()
    return figures


class Heartbeats:
    """The console's heartbeats: ``POST {safety}/heartbeat`` every ``period_s``."""

    def __init__(self, served: Served, safety: str, period_s: float) -> None:
        self.served, self.safety, self.period_s = served, safety, period_s
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, name="bench-heartbeat", daemon=True)

    def _beat(self) -> None:
        with httpx.Client(base_url=self.safety, headers=self.served.headers()) as http:
            due = time.monotonic()
            while not self.stop.is_set():
                # a late answer: the next heartbeat goes on time
                with contextlib.suppress(httpx.HTTPError):
                    http.post("/heartbeat", timeout=5)
                due = max(due + self.period_s, time.monotonic())
                self.stop.wait(max(0.0, due - time.monotonic()))

    def __enter__(self) -> Heartbeats:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=10)


def _phase(http: httpx.Client, safety: str, params: ControlBenchParams) -> dict[str, Any]:
    """Routines, e-stops between them, and what the controller and the event log say."""
    _ready(http)
    first_event = _newest_event_id(http)
    before = http.get("/api/robot/loop").json()
    outcomes: dict[str, int] = {}
    routine_faults: dict[str, int] = {}
    latencies: dict[str, list[float]] = {"safety": [], "api": []}
    t0 = time.monotonic()
    for i in range(params.routines):
        result = _routine(http, params)
        outcomes[result["outcome"]] = outcomes.get(result["outcome"], 0) + 1
        if result["outcome"] == "fault":
            kind = str(result.get("reason", "")).split(":")[0] or "fault"
            routine_faults[kind] = routine_faults.get(kind, 0) + 1
            _ready(http)
        # the phase's e-stops spread evenly over the gaps after the routines
        due = (i + 1) * params.estops // params.routines
        while (taken := len(latencies["safety"]) + len(latencies["api"])) < due:
            path = "safety" if taken % 2 == 0 else "api"
            url = f"{safety}/estop" if path == "safety" else "/api/robot/estop"
            latencies[path].append(_estop_latency(http, url))
    elapsed = time.monotonic() - t0
    after = http.get("/api/robot/loop").json()
    events = _events_since(http, first_event)
    faults: dict[str, int] = {}
    for e in events:
        if e["name"] in SUPERVISOR_FAULTS or e["name"] == "controller_lost":
            faults[e["name"]] = faults.get(e["name"], 0) + 1
    return {
        "routines": params.routines,
        "seconds": elapsed,
        "outcomes": outcomes,
        "faults": faults,
        "routine_faults": routine_faults,
        "loop": _between(before, after),
        "estop_ms": _summary([1000 * v for v in latencies["safety"]]),
        "estop_api_ms": _summary([1000 * v for v in latencies["api"]]),
    }


def _routine(http: httpx.Client, params: ControlBenchParams) -> dict[str, Any]:
    r = http.post("/api/robot/measure", json={"target": list(params.target_m)})
    if r.status_code != 202:
        raise StalkbotError(f"POST /api/robot/measure: {r.status_code} {r.text}")
    job = _wait(http, r.json()["id"])
    if job["status"] != "done":
        return {"outcome": "fault", "reason": f"job_{job['status']}: {job['error']}"}
    return dict(job["result"])


def _wait(http: httpx.Client, job_id: int, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = http.get(f"/api/jobs/{job_id}").json()
        if job["status"] in ("done", "failed", "cancelled"):
            return dict(job)
        if time.monotonic() > deadline:
            raise StalkbotError(f"job {job_id} still {job['status']} after {timeout_s:g} s")
        time.sleep(0.05)


def _ready(http: httpx.Client, after_s: float = 0.0) -> None:
    """Reset a stopped robot and wait until it is idle, reading only states the controller made
    after ``after_s`` (monotonic clock): an e-stop latched through the safety path reaches the
    API's copy of the state with the next state message."""
    deadline = time.monotonic() + 30
    while True:
        state = http.get("/api/robot/state").json()
        if float(state["t_monotonic_s"]) >= after_s and state["busy"] is None:
            if state["state"] not in ("fault", "estopped"):
                return
            http.post("/api/robot/reset")
        if time.monotonic() > deadline:
            raise StalkbotError(f"the robot did not come back to idle: {state}")
        time.sleep(0.05)


def _estop_latency(http: httpx.Client, url: str) -> float:
    t0 = time.monotonic()
    r = http.post(url)
    ack = r.json()
    if r.status_code != 200 or not ack.get("latched"):
        raise StalkbotError(f"POST {url}: {r.status_code} {r.text}")
    latency = float(ack["latched_at_s"]) - t0
    _ready(http, after_s=float(ack["latched_at_s"]))
    return latency


def _newest_event_id(http: httpx.Client) -> int:
    items = http.get("/api/robot/events", params={"limit": 1}).json()["items"]
    return int(items[0]["id"]) if items else 0


def _events_since(http: httpx.Client, first: int) -> list[dict[str, Any]]:
    time.sleep(0.5)  # the event log stores in the background
    out: list[dict[str, Any]] = []
    offset = 0
    while True:
        page = http.get("/api/robot/events", params={"limit": 1000, "offset": offset}).json()
        fresh = [e for e in page["items"] if e["id"] > first]
        out += fresh
        if len(fresh) < len(page["items"]) or not page["items"]:
            return out
        offset += len(page["items"])


def _between(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """The loop's period distribution between two histograms."""
    bin_ms = float(after["bin_ms"])
    counts = {int(k): v - int(before["periods"].get(k, 0)) for k, v in after["periods"].items()}
    counts = {k: v for k, v in counts.items() if v > 0}
    total = sum(counts.values())
    if total == 0:
        return {"ticks": 0}
    ordered = sorted(counts)

    def quantile(q: float) -> float:
        seen = 0
        for k in ordered:
            seen += counts[k]
            if seen >= q * total:
                return (k + 0.5) * bin_ms
        return (ordered[-1] + 0.5) * bin_ms

    return {
        "ticks": total,
        "period_p50_ms": quantile(0.5),
        "period_p99_ms": quantile(0.99),
        "period_max_ms": (ordered[-1] + 1) * bin_ms,
        "missed": int(after["missed"]) - int(before["missed"]),
        "skipped": int(after["skipped"]) - int(before["skipped"]),
    }


def _summary(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0}
    return {
        "n": len(values),
        "p50": statistics.median(values),
        "p99": percentile(values, 0.99),
        "max": max(values),
    }


def _upload_cloud(
    http: httpx.Client, params: ControlBenchParams, work: Path, cache: Path | None
) -> int:
    from server.bench.server import ServerBenchParams, bench_cloud

    path = bench_cloud(ServerBenchParams(cloud_points=params.cloud_points), work, cache)
    with path.open("rb") as f:
        r = http.post("/api/clouds", files={"file": (path.name, f)}, timeout=600)
    if r.status_code != 201:
        raise StalkbotError(f"POST /api/clouds: {r.status_code} {r.text}")
    return int(r.json()["id"])


class Load:
    """The loaded phase's clients (a process of their own) and its pipeline B runs."""

    def __init__(
        self, served: Served, params: ControlBenchParams, cloud_id: int, plot_id: int
    ) -> None:
        self.served, self.params, self.cloud_id = served, params, cloud_id
        ctx = multiprocessing.get_context("spawn")
        self.stop = ctx.Event()
        self.results = ctx.Queue()
        self.process = ctx.Process(
            target=_clients,
            args=(
                served.url,
                str(served.token),
                {**params.model_dump(), "plot_id": plot_id},
                self.stop,
                self.results,
            ),
            name="bench-load",
            daemon=True,
        )
        self.runs: list[float] = []
        self.run_errors: list[str] = []
        self._stop_runs = threading.Event()
        self._runner = threading.Thread(target=self._run_b, name="bench-runs", daemon=True)
        self._clients: dict[str, Any] = {}

    def _run_b(self) -> None:
        with httpx.Client(base_url=self.served.url, headers=self.served.headers()) as http:
            while not self._stop_runs.is_set():
                body = {"cloud_id": self.cloud_id, "pipeline": "stalks", "up": [0, -1, 0]}
                r = http.post("/api/runs", json=body, timeout=60)
                if r.status_code != 202:
                    self.run_errors.append(f"{r.status_code} {r.text[:200]}")
                    self._stop_runs.wait(1.0)
                    continue
                t0 = time.monotonic()
                job = _wait(http, r.json()["id"], timeout_s=900)
                if job["status"] == "done":
                    self.runs.append(time.monotonic() - t0)
                else:
                    self.run_errors.append(str(job["error"]))

    def __enter__(self) -> Load:
        self.process.start()
        self._runner.start()
        time.sleep(2.0)  # the clients connected and polling, the first run started
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._stop_runs.set()
        try:
            self._clients = self.results.get(timeout=60)
        except Exception as err:  # the load process died: say so in the figures
            self._clients = {"error": f"no figures from the load process: {err!r}"}
        self.process.join(timeout=30)
        self._runner.join(timeout=900)

    def figures(self) -> dict[str, Any]:
        """What the load did (after it stopped)."""
        return {
            "clients": self._clients,
            "pipeline_b_runs": len(self.runs),
            "pipeline_b_run_s": statistics.median(self.runs) if self.runs else None,
            "pipeline_b_errors": self.run_errors[:5],
        }


def _clients(url: str, token: str, params: dict[str, Any], stop: Any, results: Any) -> None:
    """The load process: pollers and reading writers until ``stop``; their counts."""
    os.nice(10)
    figures = asyncio.run(_load(url, token, params, stop))
    results.put(figures)


async def _load(url: str, token: str, params: dict[str, Any], stop: Any) -> dict[str, Any]:
    counts = {"polls": 0, "poll_errors": 0, "readings": 0, "reading_errors": 0}
    latencies: list[float] = []
    tag = uuid.uuid4().hex[:8]

    async def poller(i: int) -> None:
        period = 1.0 / params["poll_hz"]
        async with RawHttp(url, token) as http:
            due = time.perf_counter() + period * i / max(1, params["pollers"])
            while not stop.is_set():
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                t0 = time.perf_counter()
                code, _ = await http.request("GET", "/api/robot/state")
                latencies.append(time.perf_counter() - t0)
                counts["polls" if code == 200 else "poll_errors"] += 1
                # a poller that fell a period behind skips what it missed, as a console would
                due = max(due + period, time.perf_counter())

    async def writer(i: int) -> None:
        period = 1.0 / params["write_hz"]
        async with RawHttp(url, token) as http:
            j = 0
            while not stop.is_set():
                body = {
                    "plot_id": params["plot_id"],
                    "force_n": 70.0,
                    "notes": "bench control",
                    "request_id": f"{tag}-{i}-{j}",
                }
                code, _ = await http.request("POST", "/api/readings", json.dumps(body).encode())
                counts["readings" if code == 201 else "reading_errors"] += 1
                j += 1
                await asyncio.sleep(period)

    tasks = [asyncio.create_task(poller(i)) for i in range(params["pollers"])]
    tasks += [asyncio.create_task(writer(i)) for i in range(params["writers"])]
    await asyncio.gather(*tasks, return_exceptions=True)
    if latencies:
        counts["poll_p50_ms"] = 1000 * percentile(latencies, 0.5)
        counts["poll_p99_ms"] = 1000 * percentile(latencies, 0.99)
    return counts
