"""``stalkbot bench console`` end to end (small): a real serve, Debian's chromium, every figure
printed beside its target."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli.app import app

pytestmark = pytest.mark.slow


def test_bench_console_prints_every_figure() -> None:
    args = ["bench", "console", "--loads", "1", "--estops", "2", "--cloud-points", "5000"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, (result.output, result.exception)
    for words in (
        "first paint: median",
        "robot panel:",
        "5,000-point cloud",
        "e-stop click to latched, on the 3-D view drawing 5,000 points: p50",
        "< 100 ms at p99",
    ):
        assert words in result.output, result.output
