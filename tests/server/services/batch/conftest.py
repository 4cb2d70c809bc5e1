"""Fixtures of the batch tests: six tiny twin datasets (duo3d, one frame, a quarter of the
camera's resolution: pipeline A runs on each in well under a second), generated once per
session, and a local Ray of 2 CPUs shared by a module's Ray tests."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from batch_support import SEEDS


@pytest.fixture(scope="session")
def twin_folders(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    from pipeline.twin.generate import generate_dataset

    root = tmp_path_factory.mktemp("batch-twins")
    out = []
    for seed in SEEDS:
        folder = root / f"duo3d-{seed}"
        generate_dataset(folder, "duo3d", seed, frames=1, scale=0.25, stereo=False)
        out.append(folder)
    return out


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """A local Ray of 2 CPUs on 127.0.0.1 (no dashboard, nothing reported or downloaded)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             object_store_memory=128 * 1024 * 1024, _node_ip_address="127.0.0.1")  # fmt: skip
    try:
        yield ray
    finally:
        ray.shutdown()
