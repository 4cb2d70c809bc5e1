"""``stalkbot map``: a synthetic row in two datasets to a CSV, a PNG and the map's JSON (end to
end, in a subprocess), and one-line errors that leave nothing behind (through
:func:`server.cli.main` in the test's process: a subprocess each would cost seconds)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rowmap_support import row_stalks, write_row_dataset

from pipeline.stalks.rowmap import CSV_COLUMNS, RowMap
from server.cli import main

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]


def run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*STALKBOT, *map(str, args)], capture_output=True, text=True,
                          timeout=300, check=False)  # fmt: skip


@pytest.fixture(scope="module")
def row(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("row")
    stalks = row_stalks(2.2, 0.1, gap=(0.8, 1.3))
    a = write_row_dataset(root / "a", np.arange(0.4, 1.05, 0.15), stalks, seed=1)
    b = write_row_dataset(root / "b", np.arange(1.12, 1.8, 0.15), stalks, seed=2)
    return a, b


def test_map_writes_the_table_the_plot_and_the_json(row: tuple[Path, Path], tmp_path: Path) -> None:
    out, plot, js = tmp_path / "map.csv", tmp_path / "map.png", tmp_path / "map.json"
    r = run("map", *row, "--out", out, "--plot", plot, "--json", js, "--stitch", "poses",
            "--bin-m", "0.5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["stalks"] == 8 and summary["gaps"] == 1 and summary["datasets"] == 2
    assert summary["stalks_per_metre"] == pytest.approx(8 / 1.32, abs=1e-3)
    assert summary["out"] == str(out) and summary["plot"] == str(plot)
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 8
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = RowMap.model_validate_json(js.read_text())
    assert m.count == 8 and [len(m.bins), len(m.gaps)] == [3, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.csv", "map.json", "map.png"]


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing", "no such dataset directory"),
        ("far", "m of the row uncovered"),
        ("empty", "no stalks found along"),
        ("no-dir", "does not exist"),
        ("same", "must name different files"),
        ("bin", "bad row map parameters: --bin-m"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    row: tuple[Path, Path],
    tmp_path: Path,
    case: str,
    message: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    xs = np.arange(0.4, 0.7, 0.1)
    out, plot = tmp_path / "map.csv", tmp_path / "map.png"
    args: list[str | Path] = [row[0], "--out", out, "--plot", plot, "--stitch", "poses"]
    if case == "missing":
        args[0] = tmp_path / "nowhere"
    elif case == "far":
        args.insert(1, write_row_dataset(tmp_path / "far", xs + 30, row_stalks(31, 0.1, None)))
    elif case == "empty":
        args[0] = write_row_dataset(tmp_path / "bare", xs, [])
    elif case == "no-dir":
        args[4] = tmp_path / "no" / "map.png"
    elif case == "same":
        args[4] = out
    elif case == "bin":
        args += ["--bin-m", "0"]
    before = set(tmp_path.rglob("*"))
    monkeypatch.setattr(sys, "argv", ["stalkbot", "map", *map(str, args)])
    with pytest.raises(SystemExit) as exit_:
        main()
    out_, err = capsys.readouterr()
    assert exit_.value.code == 1, (out_, err)
    assert err.startswith("error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert out_ == "" and set(tmp_path.rglob("*")) == before
