"""The store failing under a running server, for real: a PostgreSQL server of the tests' own
stopped (``pg_ctl stop -m immediate``) while the robot drives, and the SQLite file held by
another connection (``BEGIN EXCLUSIVE``) past the busy timeout while the robot drives.

During either: the e-stop latches on every try, the robot's state answers and says the event
log waits (and why), routes that write the store (and, with PostgreSQL down, those that read
it) answer 503 in one line with a Retry-After, a job is refused, and nothing of a refused write
is kept. Afterwards the event log drains, the routes work, the robot resets and moves.

Two faults of the server are kept here as strict expected failures until they are fixed where
they live: a job that ends during the outage stays ``running`` (``server/services/jobs.py``), and a
motion refused 503 because its job row cannot be written has started all the same
(``server/api/robot.py``)."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import Api, Heartbeat, open_api, postgres_unavailable
from fault_support import (
    cache_tokens,
    estop_holds,
    moves_again,
    reset_robot,
    start_drive,
    state,
    unfinished_jobs,
    wait_for,
)
from sqlmodel import Session, func, select

from server.bench.serving import free_port
from server.store.models import Job, Plot, Reading

pytestmark = pytest.mark.slow

PG_BIN = Path("/usr/lib/postgresql/15/bin")


@dataclass
class PrivateCluster:
    """A PostgreSQL server of these tests' own (never the shared test cluster): its folder,
    port and URL."""

    base: Path
    port: int
    url: str

    def _ctl(self, *args: str) -> None:
        _as_owner([str(PG_BIN / "pg_ctl"), "-D", str(self.base / "data"), *args])

    def start(self) -> None:
        options = f"-p {self.port} -k {self.base / 'socket'} -c listen_addresses=127.0.0.1"
        self._ctl("-l", str(self.base / "server.log"), "-w", "-t", "60", "-o", options, "start")

    def stop_immediately(self) -> None:
        """As a crash would: no shutdown checkpoint, every connection cut."""
        self._ctl("-m", "immediate", "-w", "stop")

    def running(self) -> bool:
        return (self.base / "data" / "postmaster.pid").exists()


def _as_owner(cmd: list[str]) -> None:
    # PostgreSQL refuses to run as root: as root, run it as the user Debian's package made
    if os.geteuid() == 0:
        cmd = ["runuser", "-u", "postgres", "--", *cmd]
    subprocess.run(cmd, check=True, capture_output=True, timeout=90)


@contextmanager
def private_postgres() -> Iterator[PrivateCluster]:
    """initdb, start on a free port of 127.0.0.1 with its socket in its own folder, yield,
    stop and remove. The folder is made apart from pytest's (whose folders the postgres user
    cannot enter) and handed to that user when running as root."""
    if not (PG_BIN / "initdb").is_file():
        postgres_unavailable(f"{PG_BIN}/initdb is missing (apt-get install postgresql-15)")
    if os.geteuid() == 0 and shutil.which("runuser") is None:
        postgres_unavailable("as root, runuser is needed to run PostgreSQL as postgres")
    base = Path(tempfile.mkdtemp(prefix="stalkbot-pg-fault-"))
    try:
        (base / "socket").mkdir()
        if os.geteuid() == 0:
            shutil.chown(base, "postgres")
            shutil.chown(base / "socket", "postgres")
        # trust: a throw-away server on loopback for one module's tests
        _as_owner(
            [str(PG_BIN / "initdb"), "-D", str(base / "data"), "-U", "stalkbot", "-A", "trust",
             "-E", "UTF8", "--no-instructions"]
        )  # fmt: skip
        port = free_port()
        url = f"postgresql+psycopg://stalkbot@127.0.0.1:{port}/postgres"
        cluster = PrivateCluster(base, port, url)
        cluster.start()
        try:
            yield cluster
        finally:
            if cluster.running():
                cluster.stop_immediately()
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="module")
def pg() -> Iterator[PrivateCluster]:
    with private_postgres() as cluster:
        yield cluster


@pytest.fixture(scope="module")
def pg_api(pg: PrivateCluster, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with open_api(tmp_path_factory.mktemp("pg-fault"), pg.url) as api:
        cache_tokens(api)
        yield api


@pytest.fixture
def pg_up(pg: PrivateCluster, pg_api: Api) -> Iterator[Api]:
    """The app on a running private PostgreSQL, its robot reset; PostgreSQL running again
    afterwards whatever the test did."""
    if not pg.running():
        pg.start()
    wait_for(lambda: state(pg_api)["log_backlog"] == 0, 30, "the event log drained")
    reset_robot(pg_api)
    yield pg_api
    if not pg.running():
        pg.start()


def _count(api: Api, table: Any) -> int:
    with Session(api.app.state.engine) as session:
        return int(session.exec(select(func.count()).select_from(table)).one())


def _refused(api: Api, method: str, path: str, body: Any = None) -> httpx.Response:
    """A request the store's outage refuses: 503, one line saying so, a Retry-After."""
    r = api.client.request(method, path, json=body, headers=api.auth())
    assert r.status_code == 503, (method, path, r.status_code, r.text)
    detail = r.json()["detail"]
    assert "the store is unavailable" in detail and "try again" in detail, detail
    assert "\n" not in detail and "Traceback" not in detail, detail
    assert int(r.headers["retry-after"]) > 0, r.headers
    return r


TWIN = {"profile": "s7", "frames": 1, "scale": 0.1}


def test_fault_postgres_stopped_during_a_drive(pg: PrivateCluster, pg_up: Api) -> None:
    api = pg_up
    plot = api.ok("POST", "/api/plots", json={"row": "pg", "plot": "1"})
    counts = {t: _count(api, t) for t in (Plot, Job, Reading)}
    with Heartbeat(api):
        start_drive(api)
        pg.stop_immediately()
        estop_holds(api)
        wait_for(lambda: state(api)["log_error"] is not None, 5, "the log says it waits")
        s = state(api)
        assert s["log_backlog"] > 0 and "OperationalError" in s["log_error"], s
        _refused(api, "GET", "/api/plots")
        _refused(api, "POST", "/api/plots", {"row": "pg", "plot": "2"})
        _refused(api, "POST", "/api/readings", {"plot_id": plot["id"], "force_n": 50.0})
        _refused(api, "POST", "/api/datasets/twin", TWIN)
        estop_holds(api)
        assert state(api)["log_backlog"] > 0
    pg.start()
    wait_for(lambda: state(api)["log_backlog"] == 0, 30, "the event log drained")
    assert state(api)["log_error"] is None
    page = api.ok("GET", "/api/plots", "viewer", params={"limit": 1000})
    assert [p["plot"] for p in page["items"] if p["row"] == "pg"] == ["1"]
    # the refused plot, reading and twin job left no row (the drive's job row is its own)
    assert _count(api, Plot) == counts[Plot] and _count(api, Reading) == counts[Reading]
    assert _count(api, Job) == counts[Job] + 1
    events = api.ok("GET", "/api/robot/events?limit=20", "viewer")["items"]
    assert sum(e["name"] == "estop" and e["detail"].startswith("api") for e in events) >= 10
    moves_again(api)
    assert api.ok("POST", "/api/plots", json={"row": "pg", "plot": "3"})["plot"] == "3"


def test_fault_postgres_stopped_the_drives_job_row_ends(pg: PrivateCluster, pg_up: Api) -> None:
    api = pg_up
    with Heartbeat(api):
        drive = start_drive(api)
        pg.stop_immediately()
        estop_holds(api, tries=1)
        time.sleep(1.0)  # the drive has stopped; its job's end is refused by the store
    pg.start()
    wait_for(lambda: state(api)["log_backlog"] == 0, 30, "the event log drained")
    deadline = time.monotonic() + 15
    while unfinished_jobs(api.app.state.engine) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert unfinished_jobs(api.app.state.engine) == []
    job = api.ok("GET", f"/api/jobs/{drive}", "viewer")
    assert job["status"] == "failed" and "estop" in job["error"], job


def test_fault_postgres_stopped_a_refused_jog_does_not_move(pg: PrivateCluster, pg_up: Api) -> None:
    api = pg_up
    q0 = float(state(api)["q"][0])
    pg.stop_immediately()
    with Heartbeat(api):
        _refused(api, "POST", "/api/robot/jog", {"joint": 0, "delta": 0.2})
        time.sleep(1.0)  # a 0.2 m jog takes about 0.4 s
    assert abs(float(state(api)["q"][0]) - q0) < 0.01, "the refused jog moved the stage"


# -- SQLite held by another process ------------------------------------------------------------


@contextmanager
def _locked(db: Path) -> Iterator[None]:
    """Another connection holding SQLite's write lock (``BEGIN EXCLUSIVE``) until the block
    ends: every other writer waits out its busy timeout (10 s) and is refused; readers go on
    (WAL)."""
    conn = sqlite3.connect(db, timeout=30, isolation_level=None)
    try:
        conn.execute("BEGIN EXCLUSIVE")
        yield
    finally:
        conn.execute("ROLLBACK")
        conn.close()


def _in_thread(fn: Any, *args: Any) -> tuple[threading.Thread, list[Any]]:
    """``fn(*args)`` on a thread: the thread and a list that gets its return or exception."""
    out: list[Any] = []

    def run() -> None:
        try:
            out.append(fn(*args))
        except BaseException as exc:  # handed to the test's thread
            out.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def test_fault_sqlite_locked_during_a_drive(tmp_path: Path) -> None:
    with open_api(tmp_path / "data") as api:
        cache_tokens(api)
        reset_robot(api)
        counts = {t: _count(api, t) for t in (Plot, Job)}
        with Heartbeat(api):
            drive = start_drive(api)
            with _locked(api.settings.data / "stalkbot.db"):
                t0 = time.monotonic()
                estop_holds(api)
                # each of these waits out the busy timeout, so they wait together
                writes = [
                    _in_thread(_refused, api, "POST", "/api/plots", {"row": "lk", "plot": "1"}),
                    _in_thread(_refused, api, "POST", "/api/datasets/twin", TWIN),
                ]
                assert api.ok("GET", "/api/plots", "viewer")["total"] == counts[Plot]  # reads go on
                wait_for(lambda: state(api)["log_error"] is not None, 20, "the log says it waits")
                s = state(api)
                assert s["log_backlog"] > 0 and "database is locked" in s["log_error"], s
                estop_holds(api)
                for thread, out in writes:
                    thread.join(timeout=30)
                    assert out and not isinstance(out[0], BaseException), out  # it answered
                held_s = time.monotonic() - t0
        wait_for(lambda: state(api)["log_backlog"] == 0, 30, "the event log drained")
        assert state(api)["log_error"] is None and held_s > 10
        assert _count(api, Plot) == counts[Plot]
        # the refused twin job left no row: only the drive's is new
        assert _count(api, Job) == counts[Job] + 1
        # its end was refused once and stored at JobManager's second try (with that refusal as
        # its error, not the e-stop's: server/services/jobs.py)
        ended = api.wait(drive, timeout_s=30)
        assert ended["status"] == "failed", ended
        moves_again(api)
        assert api.ok("POST", "/api/plots", json={"row": "lk", "plot": "2"})["plot"] == "2"
        assert unfinished_jobs(api.app.state.engine) == []
