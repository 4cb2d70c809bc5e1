"""``--record`` and ``--records-dir`` of every ``stalkbot bench ...`` command, and ``stalkbot bench
report``: a recorded run's figures are appended to ``benchmarks/<name>.json`` and
``BENCHMARKS.md`` is regenerated (:mod:`server.bench.records`)."""

from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import typer

from server.bench.records import RECORDS_DIR, append_record, write_report

RecordOption = Annotated[
    bool,
    typer.Option(
        "--record", help="append the figures to RECORDS_DIR/<name>.json and regenerate the report"
    ),
]
RecordsDir = Annotated[
    Path, typer.Option(help="the benchmark records folder (BENCHMARKS.md is written beside it)")
]


def bench_names() -> list[str]:
    """Every benchmark ``stalkbot bench`` runs (its subcommands but ``report``)."""
    from server.cli.app import COMMANDS

    return [name for name in COMMANDS["bench"] if name != "report"]


def command_line(argv: Sequence[str] | None = None) -> str:
    """The running command as typed (``argv``, default ``sys.argv``) without ``--record`` and
    ``--records-dir``: the options given, not the defaults, which the record's parameters
    hold."""
    words = list(sys.argv if argv is None else argv)[1:]
    kept = []
    skip = False
    for word in words:
        if skip:
            skip = False
        elif word == "--records-dir":
            skip = True
        elif word != "--record" and not word.startswith("--records-dir="):
            kept.append(word)
    return shlex.join(["stalkbot", *kept])


def record_run(
    name: str,
    parameters: dict[str, Any],
    figures: dict[str, Any],
    key_figures: Sequence[str],
    *,
    record: bool,
    records_dir: Path,
) -> None:
    """If ``record``: append the run to ``records_dir/<name>.json``, regenerate the report, and
    say where both went (on stderr, so the printout stays the figures)."""
    if not record:
        return
    path = append_record(records_dir, name, command_line(), parameters, figures, key_figures)
    report = write_report(records_dir, bench_names())
    typer.echo(f"recorded in {path}; {report} regenerated", err=True)


def bench_report(records_dir: RecordsDir = RECORDS_DIR) -> None:
    """Write BENCHMARKS.md from the benchmark records (benchmarks/*.json)."""
    print(write_report(records_dir, bench_names()))
