"""What the fault tests share: the checks every fault must pass (the e-stop latches on every try
while the fault holds, no job row is left queued or running, the robot resets and moves
afterwards) and the robot's motions they run the fault under."""

from __future__ import annotations

import time
from typing import Any

from api_support import Api
from sqlalchemy import Engine
from sqlmodel import Session, select

from server.store.models import Job, JobStatus

ESTOP_TRIES = 5


def state(api: Api) -> dict[str, Any]:
    return api.ok("GET", "/api/robot/state", "viewer")  # type: ignore[no-any-return]


def wait_for(predicate: Any, timeout_s: float, what: str) -> float:
    """Poll ``predicate()`` until it is true; how long it took (fails after ``timeout_s``)."""
    t0 = time.monotonic()
    while not predicate():
        assert time.monotonic() - t0 < timeout_s, f"{what}: not within {timeout_s} s"
        time.sleep(0.02)
    return time.monotonic() - t0


def cache_tokens(api: Api) -> None:
    """Each role's token used once, so the server knows it without the store (as a console
    logged in before the fault)."""
    for role in api.tokens:
        api.ok("GET", "/api/me", role)


def reset_robot(api: Api) -> None:
    """E-stop, wait for any motion to end, reset: the robot inactive and still."""
    api.ok("POST", "/api/robot/estop", "viewer")
    wait_for(lambda: state(api)["busy"] is None, 10, "the robot at rest")
    api.ok("POST", "/api/robot/reset")
    assert state(api)["state"] == "inactive"


def start_drive(api: Api, metres: float = 2.0) -> int:
    """A drive along the row (heartbeats are the caller's), running; its job's id."""
    x0 = float(state(api)["x_m"])
    api.ok("POST", "/api/robot/heartbeat")
    job_id = int(api.ok("POST", "/api/robot/move", json={"x": x0 + metres})["id"])

    def moving() -> bool:
        api.ok("POST", "/api/robot/heartbeat")
        return state(api)["busy"] is not None

    wait_for(moving, 5, "the drive started")
    return job_id


def estop_holds(api: Api, tries: int = ESTOP_TRIES, role: str = "viewer") -> list[float]:
    """``POST /api/robot/estop`` ``tries`` times, 0.1 s apart: every answer 2xx with
    ``latched: true`` and the state e-stopped; each answer's time (s)."""
    times = []
    for i in range(tries):
        t0 = time.perf_counter()
        r = api.client.post("/api/robot/estop", headers=api.auth(role))
        times.append(time.perf_counter() - t0)
        assert r.is_success, (i, r.status_code, r.text)
        ack = r.json()
        assert ack["latched"] is True and ack["state"] == "estopped", (i, ack)
        time.sleep(0.1)
    assert state(api)["state"] == "estopped"
    return times


def unfinished_jobs(engine: Engine) -> list[tuple[int, str, str]]:
    """Job rows still queued or running: (id, kind, status)."""
    with Session(engine) as session:
        rows = session.exec(
            select(Job).where(Job.status.in_([JobStatus.queued, JobStatus.running]))  # type: ignore[attr-defined]
        ).all()
        return [(int(j.id or 0), j.kind, str(j.status)) for j in rows]


def moves_again(api: Api) -> None:
    """Reset, then a short jog that must finish (heartbeats sent meanwhile)."""
    reset_robot(api)
    api.ok("POST", "/api/robot/heartbeat")
    job_id = api.ok("POST", "/api/robot/jog", json={"joint": 0, "delta": 0.02})["id"]
    deadline = time.monotonic() + 20
    while True:
        api.ok("POST", "/api/robot/heartbeat")
        job = api.ok("GET", f"/api/jobs/{job_id}", "viewer")
        if job["status"] in ("done", "failed", "cancelled"):
            break
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
    assert job["status"] == "done", job
