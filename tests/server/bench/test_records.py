"""Benchmark records: appending keeps every earlier record, the report shows the latest figures
and the history, a failed write leaves the file as it was, and a corrupt file is a clear error."""

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import StalkbotError
from server.bench.records import append_record, read_records, render_report, write_report

KEYS = ["state.p99_ms", "startup_s"]


def _append(folder: Path, p99_ms: float, day: int) -> Path:
    return append_record(
        folder,
        "server",
        "stalkbot bench server --state-clients 2",
        {"state_clients": 2},
        {"startup_s": np.float64(1.25), "state": {"p99_ms": p99_ms, "clients": 2}},
        KEYS,
        date=datetime(2025, 1, day, tzinfo=UTC),
    )


def test_append_twice_then_render(tmp_path: Path) -> None:
    folder = tmp_path / "benchmarks"  # missing: append makes it
    _append(folder, 12.5, 1)
    path = _append(folder, 7.25, 2)
    records = json.loads(path.read_text())
    assert [r["figures"]["state"]["p99_ms"] for r in records] == [12.5, 7.25]
    latest = records[-1]
    assert latest["date"] == "2025-01-02T00:00:00+00:00"
    assert latest["figures"]["startup_s"] == 1.25  # a NumPy scalar is written as its number
    assert latest["command"] == "stalkbot bench server --state-clients 2"
    assert latest["parameters"] == {"state_clients": 2}
    assert set(latest["commit"]) == {"sha", "dirty"}
    assert len(latest["commit"]["sha"]) == 40
    machine = latest["machine"]
    assert {"hostname", "cpu", "cores", "ram_gb", "os", "python", "load_average"} <= set(machine)
    assert len(machine["load_average"]) == 3

    text = render_report(folder, ["server", "twin"])
    section = text.split("## bench server", 1)[1].split("## bench", 1)[0]
    assert "| `state.p99_ms` | 7.25 |" in section  # the latest record's figures
    assert "| `state.clients` | 2 |" in section
    history = section.split("History", 1)[1]
    assert "| `state.p99_ms` | `startup_s` |" in history
    rows = [line for line in history.splitlines() if line.startswith("| 2025-")]
    assert [r.split(" | ")[0] for r in rows] == [
        "| 2025-01-02T00:00:00+00:00",
        "| 2025-01-01T00:00:00+00:00",
    ]
    assert rows[1].endswith("| 12.5 | 1.25 |")
    assert "- [bench twin](#bench-twin)" in text
    assert "No record yet: `stalkbot bench twin --record`." in text

    out = write_report(folder, ["server"])
    assert out == tmp_path / "BENCHMARKS.md" and out.read_text() == render_report(
        folder, ["server"]
    )


def test_a_key_figure_whose_name_holds_a_dot(tmp_path: Path) -> None:
    figures = {"SGBM, 1.1 MP": {"wall_s": 0.5}}
    append_record(tmp_path, "frontend", "stalkbot bench frontend", {}, figures,
                  ["SGBM, 1.1 MP.wall_s"])  # fmt: skip
    history = render_report(tmp_path).split("History", 1)[1]
    assert history.splitlines()[-1].endswith("| 0.5 |")


def test_a_failed_write_leaves_the_file_whole(tmp_path: Path) -> None:
    path = _append(tmp_path, 12.5, 1)
    before = path.read_bytes()
    with pytest.raises(TypeError, match="not JSON"):
        # The bad figure comes after the earlier record: the write fails half way through.
        append_record(tmp_path, "server", "stalkbot bench server", {}, {"x": object()})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["server.json"]  # no temporary left


@pytest.mark.parametrize("text", ['[{"date": ', '{"date": "2025"}', "[1, 2]"])
def test_a_corrupt_file_is_a_clear_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "server.json"
    path.write_text(text)
    with pytest.raises(StalkbotError, match=r"server\.json: not a benchmark records file"):
        read_records(path)
    with pytest.raises(StalkbotError, match=r"server\.json: not a benchmark records file"):
        _append(tmp_path, 1.0, 1)
    with pytest.raises(StalkbotError, match=r"server\.json: not a benchmark records file"):
        render_report(tmp_path)
    assert path.read_text() == text
