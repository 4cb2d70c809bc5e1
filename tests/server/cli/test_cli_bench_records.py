"""``stalkbot bench ... --record`` and ``stalkbot bench report`` through the executable, with
``--records-dir`` in a temporary folder (never the repository's ``benchmarks/``)."""

import json
import subprocess
import sys
from pathlib import Path

from server.cli.bench_records import bench_names, command_line

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
TWIN = ["bench", "twin", "--profile", "s7", "--scale", "0.1", "--frames", "1", "--runs", "1"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*STALKBOT, *args], capture_output=True, text=True, timeout=300)


def test_bench_twin_record_appends_and_regenerates_the_report(tmp_path: Path) -> None:
    folder = tmp_path / "benchmarks"
    proc = run(*TWIN, "--no-stereo", "--record", "--records-dir", str(folder))
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # the printout is still the figures alone
    proc = run(*TWIN, "--no-stereo", "--record", f"--records-dir={folder}")
    assert proc.returncode == 0, proc.stderr
    records = json.loads((folder / "twin.json").read_text())
    assert len(records) == 2
    first = records[0]
    assert first["figures"] == printed
    assert first["parameters"]["scale"] == 0.1 and first["parameters"]["stereo"] is False
    assert first["command"] == "stalkbot " + " ".join(TWIN) + " --no-stereo"
    assert first["key_figures"] == [
        "wall_s_median",
        "size_mb_median",
        "stereo_median_rel_depth_error_on_stalks",
    ]
    report = (tmp_path / "BENCHMARKS.md").read_text()
    latest = records[-1]["figures"]["wall_s_median"]
    assert f"| `wall_s_median` | {latest:.4g} |" in report  # the latest record's figures
    assert report.count("| 20") >= 2  # both records in the history table

    (tmp_path / "BENCHMARKS.md").unlink()
    proc = run("bench", "report", "--records-dir", str(folder))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "BENCHMARKS.md").read_text() == report


def test_without_record_nothing_is_written(tmp_path: Path) -> None:
    proc = run(*TWIN, "--no-stereo", "--records-dir", str(tmp_path / "benchmarks"))
    assert proc.returncode == 0, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_corrupt_records_file_is_one_line_and_exit_1(tmp_path: Path) -> None:
    folder = tmp_path / "benchmarks"
    folder.mkdir()
    (folder / "twin.json").write_text("[{")
    proc = run("bench", "report", "--records-dir", str(folder))
    assert proc.returncode == 1
    assert "twin.json: not a benchmark records file" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_every_bench_takes_record_and_records_dir() -> None:
    for name in bench_names():
        proc = run("bench", name, "--help")
        assert proc.returncode == 0, proc.stderr
        assert "--record" in proc.stdout and "--records-dir" in proc.stdout, name


def test_the_command_line_drops_the_record_options() -> None:
    argv = ["/x/stalkbot", "bench", "arm", "--record", "--records-dir", "/t", "--seed", "3"]
    assert command_line(argv) == "stalkbot bench arm --seed 3"
    assert command_line(["stalkbot", "bench", "arm", "--records-dir=/t"]) == "stalkbot bench arm"
