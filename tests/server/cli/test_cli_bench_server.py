"""``stalkbot bench server`` end to end with tiny counts: a real ``stalkbot serve`` is started,
measured and stopped, every figure is printed beside its target and written as JSON (and the
reading inserts on PostgreSQL too when the tests have one)."""

from __future__ import annotations

import json
import math
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cloud import PointCloud, write_cloud
from server.cli import app


@contextmanager
def _spare_postgres() -> Iterator[str | None]:
    """A fresh PostgreSQL database when the tests have PostgreSQL (dropped after), else None."""
    url = os.environ.get("STALKBOT_TEST_POSTGRES_URL")
    if not url:
        yield None
        return
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url
    from sqlalchemy.pool import NullPool

    admin = create_engine(url, isolation_level="AUTOCOMMIT", poolclass=NullPool)
    name = f"stalkbot_bench_{uuid.uuid4().hex[:10]}"
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(url).set(database=name).render_as_string(False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.mark.slow
def test_bench_server_with_tiny_counts(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 1, 4000)
    phi = rng.uniform(0, 2 * math.pi, 4000)
    xyz = np.column_stack([0.01 * np.cos(phi), -t, 0.5 + 0.01 * np.sin(phi)])
    cloud = write_cloud(PointCloud(xyz, np.full(xyz.shape, 120, np.uint8)), tmp_path / "c.ply")
    out = tmp_path / "figures.json"
    args = [
        "bench",
        "server",
        "--state-clients",
        "4",
        "--state-requests",
        "40",
        "--ws-clients",
        "2",
        "--ws-seconds",
        "0.5",
        "--readings",
        "10",
        "--reading-clients",
        "2",
        "--readings-per-client",
        "5",
        "--cloud",
        str(cloud),
        "--cloud-points",
        "3000",
        "--warm-runs",
        "1",
        "--json",
        str(out),
    ]
    with _spare_postgres() as pg:
        if pg is not None:
            args += ["--database-url", pg]
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, (result.output, result.exception)
    printed = result.output
    for words in (
        "first /api/health 200",
        "GET /api/robot/state, 4 clients polling at 10 Hz each, 40 requests",
        "4 clients each asking as soon as answered",
        "state WebSocket, 2 clients",
        "reading inserts on sqlite",
        "stalks run on 3,000 points",
        "load average",
    ):
        assert words in printed, printed
    figures = json.loads(out.read_text())
    assert 0 < figures["startup_s"] < 60
    assert figures["state"]["requests"] == 40 and figures["state"]["p99_ms"] > 0
    assert figures["state_saturated"]["requests"] == 40
    assert figures["websocket"]["min_hz"] > 5
    sqlite = figures["readings"]["sqlite"]
    assert sqlite["sequential"] == 10 and sqlite["concurrent"] == 10
    assert sqlite["sequential_per_s"] > 0 and sqlite["concurrent_per_s"] > 0
    if pg is not None:
        assert "reading inserts on postgresql" in printed
        assert figures["readings"]["postgresql"]["concurrent_per_s"] > 0
    d = figures["detection"]
    assert d["points"] == 3000 and len(d["runs"]) == 2
    assert d["first"]["job_s"] >= d["first"]["pipeline_s"] > 0
    assert d["warm"]["overhead_s"] == d["runs"][1]["overhead_s"]
