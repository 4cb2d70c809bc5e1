"""Benchmark records: every ``stalkbot bench ... --record`` run appends one record (the commit, the
machine, the date, the command's parameters and its figures) to ``benchmarks/<name>.json``, and
``BENCHMARKS.md`` is rendered from those files. Measured figures live here, not in docstrings or
the README: a figure is only as good as the commit and machine it was measured on, and a record
names both.

A records file is a JSON list of records, oldest first. Both files are written whole through
:func:`pipeline.cloud.atomic_write`, so an interrupted run never leaves half a file.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.cloud import atomic_write
from pipeline.errors import StalkbotError

REPO = Path(__file__).resolve().parents[2]
"""The repository whose commit a record names."""

RECORDS_DIR = REPO / "benchmarks"
"""Where ``--record`` appends by default."""

REPORT_NAME = "BENCHMARKS.md"
"""The report's file name; it is written beside the records folder."""

HISTORY_ROWS = 20
"""Records shown in a benchmark's history table (the newest; the JSON file keeps them all)."""


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_facts() -> dict[str, Any]:
    """The machine a run is on: host, CPU model, cores, RAM, OS, Python, and the load average
    at the end of the run (other work on the machine makes timings noisy)."""
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return {
        "hostname": socket.gethostname(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "ram_gb": round(ram / 2**30, 1),
        "os": platform.platform(),
        "python": platform.python_version(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


def commit_facts(repo: Path = REPO) -> dict[str, Any]:
    """``git rev-parse HEAD`` of ``repo`` and whether its work tree differs from it (the records
    and the report themselves aside); ``None`` and ``None`` outside a git checkout."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True
            )
        except (OSError, subprocess.CalledProcessError):
            return None
        return done.stdout

    sha = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--", ".", f":!{RECORDS_DIR.name}", f":!{REPORT_NAME}")
    return {
        "sha": None if sha is None else sha.strip(),
        "dirty": None if status is None else bool(status.strip()),
    }


def read_records(path: Path) -> list[dict[str, Any]]:
    """The records of one benchmark's file ([] if there is none), or a one-line error naming the
    file if it is not a JSON list of records."""
    if not path.exists():
        return []
    try:
        records = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StalkbotError(f"{path}: not a benchmark records file ({exc})") from None
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise StalkbotError(
            f"{path}: not a benchmark records file (expected a JSON list of records)"
        )
    return records


def _scalar(value: Any) -> Any:
    # NumPy scalars (a median, a percentile) are written as the plain numbers they hold.
    if hasattr(value, "item") and getattr(value, "shape", None) == ():
        return value.item()
    raise TypeError(f"a benchmark figure of type {type(value).__name__} is not JSON")


def append_record(
    records_dir: Path,
    name: str,
    command: str,
    parameters: dict[str, Any],
    figures: dict[str, Any],
    key_figures: Sequence[str] = (),
    *,
    date: datetime | None = None,
) -> Path:
    """Append a record of benchmark ``name`` (run as ``command``) to ``records_dir/<name>.json``
    (the folder is made if missing) and return the file. ``key_figures`` are dotted paths into
    ``figures`` (``"state.p99_ms"``) that the report's history table shows."""
    records_dir.mkdir(parents=True, exist_ok=True)
    path = records_dir / f"{name}.json"
    records = read_records(path)
    records.append(
        {
            "date": (date or datetime.now(UTC)).isoformat(timespec="seconds"),
            "commit": commit_facts(),
            "machine": machine_facts(),
            "command": command,
            "parameters": parameters,
            "figures": figures,
            "key_figures": list(key_figures),
        }
    )
    with atomic_write(path, "w") as f:
        # Streamed, so a figure JSON cannot hold fails inside the write and leaves the old file.
        json.dump(records, f, indent=1, default=_scalar)  # type: ignore[arg-type]
        f.write("\n")  # type: ignore[arg-type]
    return path


def _flatten(value: Any, prefix: str = "") -> Iterable[tuple[str, Any]]:
    if isinstance(value, dict) and value:  # an empty dict is a leaf: shown as {}
        for k, v in value.items():
            yield from _flatten(v, f"{prefix}.{k}" if prefix else str(k))
    else:
        yield prefix, value


def _text(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and all(isinstance(x, int | float) for x in value):
        text = "[" + ", ".join(_text(x) for x in value) + "]"
        return text if len(text) <= 60 else f"{text[:57]}..."
    if isinstance(value, list | dict):
        text = json.dumps(value)
        return text if len(text) <= 60 else f"{text[:57]}..."
    return str(value).replace("|", "\\|").replace("\n", " ")


def _figure(figures: dict[str, Any], path: str) -> Any:
    # Looked up among the flattened paths: a key may hold a dot itself ("SGBM, 1.1 MP").
    return dict(_flatten(figures)).get(path)


def _commit(record: dict[str, Any]) -> str:
    c = record.get("commit") or {}
    sha = (c.get("sha") or "unknown")[:10]
    return f"`{sha}`" + (" (dirty)" if c.get("dirty") else "")


def _machine(record: dict[str, Any]) -> str:
    m = record.get("machine") or {}
    load = m.get("load_average") or [None]
    return f"{m.get('hostname', '?')}, {m.get('cores', '?')} cores, load {_text(load[0])}"


def _section(name: str, records: list[dict[str, Any]], folder: str) -> list[str]:
    latest = records[-1]
    m = latest.get("machine") or {}
    lines = [
        f"## bench {name}",
        "",
        f"Latest of {len(records)} records in [`{folder}/{name}.json`]({folder}/{name}.json): "
        f"{latest.get('date', '?')}, commit {_commit(latest)}, on {m.get('hostname', '?')} "
        f"({m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('ram_gb', '?')} GB RAM, "
        f"{m.get('os', '?')}, Python {m.get('python', '?')}), load average "
        f"{' / '.join(_text(x) for x in m.get('load_average') or [])} at the end.",
        "",
        f"Command: `{latest.get('command', '?')}`; parameters: "
        + (
            ", ".join(f"`{k}={_text(v)}`" for k, v in _flatten(latest.get("parameters") or {}) if k)
            or "defaults"
        ),
        "",
        "| figure | value |",
        "| --- | --- |",
    ]
    lines += [f"| `{k}` | {_text(v)} |" for k, v in _flatten(latest.get("figures") or {}) if k]
    keys = latest.get("key_figures") or []
    lines += ["", "History (newest first):", ""]
    lines.append("| date | commit | machine | " + " | ".join(f"`{k}`" for k in keys) + " |")
    lines.append("| --- " * (3 + len(keys)) + "|")
    for r in reversed(records[-HISTORY_ROWS:]):
        values = [_text(_figure(r.get("figures") or {}, k)) for k in keys]
        lines.append(
            f"| {r.get('date', '?')} | {_commit(r)} | {_machine(r)} | " + " | ".join(values) + " |"
        )
    return [*lines, ""]


def render_report(records_dir: Path, names: Sequence[str] = ()) -> str:
    """``BENCHMARKS.md``: per benchmark (every ``records_dir/*.json``, and each of ``names``) the
    latest record's figures and the history of earlier ones; a benchmark in ``names`` without
    records gets a line saying how to record it. Each section's anchor is ``#bench-<name>``."""
    found = sorted(p.stem for p in records_dir.glob("*.json")) if records_dir.is_dir() else []
    folder = records_dir.name
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `stalkbot bench report` from `{folder}/*.json`; do not edit by hand. Each "
        "`stalkbot bench NAME --record` run appends a record (commit, machine, date, parameters, "
        "figures) and regenerates this file. Timings depend on the machine and on what else it "
        "was running: each record gives the load average at the end of its run.",
        "",
    ]
    every = list(dict.fromkeys([*names, *found]))
    lines += [f"- [bench {n}](#bench-{n})" for n in every]
    lines.append("")
    for name in every:
        records = read_records(records_dir / f"{name}.json")
        if records:
            lines += _section(name, records, folder)
        else:
            lines += [
                f"## bench {name}",
                "",
                f"No record yet: `stalkbot bench {name} --record`.",
                "",
            ]
    return "\n".join(lines).rstrip() + "\n"


def write_report(records_dir: Path, names: Sequence[str] = ()) -> Path:
    """Write :func:`render_report` to ``BENCHMARKS.md`` beside ``records_dir``; return its path."""
    out = records_dir.parent / REPORT_NAME
    text = render_report(records_dir, names)
    with atomic_write(out, "w") as f:
        f.write(text)  # type: ignore[arg-type]
    return out
