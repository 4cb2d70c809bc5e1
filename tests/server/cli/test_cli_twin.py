"""``stalkbot twin`` end to end through the executable: a small dataset, its summary, and a
one-line error with exit code 1 (and no output directory) for every kind of bad input."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]


def run(*args: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*STALKBOT, *map(str, args)], capture_output=True, text=True, timeout=300)


def assert_one_line_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_generate_and_info(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    proc = run(
        "twin", "generate", out, "--profile", "duo3d", "--seed", 4, "--frames", 2, "--scale", 0.25
    )
    assert proc.returncode == 0, proc.stderr
    assert "2 frames" in proc.stdout and "stalks" in proc.stdout and " s" in proc.stdout
    assert (out / "manifest.json").is_file() and (out / "frames" / "0001_stereo.ply").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]
    info = run("twin", "info", out)
    assert info.returncode == 0, info.stderr
    assert "profile duo3d" in info.stdout and "188x120 grey" in info.stdout
    assert "truth:" in info.stdout


@pytest.mark.slow
def test_generate_a_variant_records_its_field(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    proc = run("twin", "generate", out, "--profile", "duo3d", "--frames", 1, "--scale", 0.25,
               "--no-stereo", "--variant", "clumps")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    field = json.loads((out / "manifest.json").read_text())["generator"]["params"]["field"]
    assert field["clump_probability"] == pytest.approx(1 / 3)
    assert field["standing_leaf_probability"] == field["hidden_stalk_probability"] == 0.0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--profile", "kinect"), "unknown profile"),
        (("--seed", "-3"), "seed must be >= 0"),
        (("--frames", "0"), "frames must be at least 1"),
        (("--scale", "0"), "scale must be in (0, 1]"),
        (("--scale", "1.5"), "scale must be in (0, 1]"),
        (("--row-length", "0.2", "--frames", "20"), "too short"),
        (("--variant", "dense"), "unknown variant 'dense'; use one of baseline, leaves, clumps"),
    ],
)
def test_bad_arguments(tmp_path: Path, args: tuple[str, ...], needle: str) -> None:
    out = tmp_path / "ds"
    proc = run("twin", "generate", out, "--scale", "0.1", "--no-stereo", *args)
    assert_one_line_error(proc, needle)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_non_empty_or_unwritable_out(tmp_path: Path) -> None:
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    assert_one_line_error(run("twin", "generate", full, "--scale", "0.1"), "not an empty")
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert_one_line_error(run("twin", "generate", afile / "sub", "--scale", "0.1"), "parent")
    assert_one_line_error(
        run("twin", "generate", "/proc/stalkbot-twin", "--scale", "0.1"), "/proc/stalkbot-twin"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "full"]


@pytest.mark.slow
def test_info_on_corrupt_manifest(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text('{"format_version": 1}')
    assert_one_line_error(run("twin", "info", tmp_path), "manifest.json: not a dataset manifest")
    assert_one_line_error(run("twin", "info", tmp_path / "missing"), "no such dataset")


@pytest.mark.slow
def test_bench_twin_prints_figures() -> None:
    proc = run("bench", "twin", "--profile", "s7", "--scale", 0.1, "--frames", 1, "--runs", 1)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)
    assert figures["image"] == "205x109" and figures["wall_s_median"] > 0
    assert 0 <= figures["stereo_median_rel_depth_error_on_stalks"] < 0.2
