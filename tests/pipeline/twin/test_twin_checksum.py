"""Pinned twin output: the same seed must keep giving the same data.

Speed work on the generator (rendering, texturing, writing, threading) must not change what it
makes. The label images are pinned bit for bit (sha256 of the decoded array: integers, the same
on every machine seen); the truth and the float outputs (the rendered cloud, the stereo cloud,
the left image) are pinned as fingerprints within float noise: the truth's numbers (how many,
their sum and sum of squares), each cloud's size, mean position and mean colour, the image's
mean. numpy's SIMD kernels (sin, exp, power...), OpenBLAS and OpenCV differ in the last bits
between CPUs (AVX-512 or not, one vendor's or another's), so a float32 render differs in a few
pixels and points from machine to machine: exact checksums of those held on one machine and
failed on the next. A change to what the generator makes moves these fingerprints past the
tolerances (a draw from another random stream, a texture's brightness, a point in a hundred
dropped); the last bits do not. Take a new pin with :func:`fingerprint`.

``flash`` and ``duo3d`` are the field before the hard cases of issue 16 (variant ``baseline``):
the hard cases draw from their own streams, so with them off the output is still the one pinned
before they existed. ``flash_mixed`` pins the default mix.
"""

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.twin import generate_dataset, variant_params
from pipeline.twin.dataset import TwinDataset

pytestmark = pytest.mark.slow

POINTS_RTOL = 2e-3
"""A cloud's size may move by this share (a few points of a float32 render's edges)."""
MEAN_ATOL_M = 5e-4
"""A cloud's mean position may move this far (m)."""
COLOUR_ATOL = 0.1
"""A mean colour or an image's mean may move this much (0-255)."""
TRUTH_RTOL = 1e-9
"""The truth's sums may move by this share (its numbers are float64 from the same draws)."""


def _numbers(value: Any) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [float(value)]
    if isinstance(value, dict):
        return [x for v in value.values() for x in _numbers(v)]
    if isinstance(value, list):
        return [x for v in value for x in _numbers(v)]
    return []


def fingerprint(ds: TwinDataset) -> dict[str, Any]:
    """The pinned facts of a dataset's truth and of its last frame's outputs."""
    f = ds.frames[-1]
    cloud, stereo = f.cloud(), f.stereo_cloud()
    assert stereo is not None and cloud.rgb is not None and stereo.rgb is not None
    numbers = np.array(_numbers(json.loads((ds.root / "truth.json").read_text())))
    labels = np.ascontiguousarray(f.labels())
    digest = hashlib.sha256(str(labels.dtype).encode() + str(labels.shape).encode())
    digest.update(labels.tobytes())
    return {
        "truth": [len(numbers), float(numbers.sum()), float((numbers**2).sum())],
        "labels": digest.hexdigest()[:16],
        "cloud": [len(cloud), *cloud.xyz.mean(0).tolist(), float(cloud.rgb.mean())],
        "stereo": [len(stereo), *stereo.xyz.mean(0).tolist(), float(stereo.rgb.mean())],
        "left": float(f.left_image().mean()),
    }


def _assert_pinned(found: dict[str, Any], pin: dict[str, Any]) -> None:
    assert found["labels"] == pin["labels"]
    assert found["truth"][0] == pin["truth"][0]
    assert found["truth"][1:] == pytest.approx(pin["truth"][1:], rel=TRUTH_RTOL)
    for name in ("cloud", "stereo"):
        (n, *mean, colour), (pin_n, *pin_mean, pin_colour) = found[name], pin[name]
        assert n == pytest.approx(pin_n, rel=POINTS_RTOL), name
        assert mean == pytest.approx(pin_mean, abs=MEAN_ATOL_M), name
        assert colour == pytest.approx(pin_colour, abs=COLOUR_ATOL), name
    assert found["left"] == pytest.approx(pin["left"], abs=COLOUR_ATOL)


PINS: dict[str, dict[str, Any]] = {
    "flash": {
        "truth": [1792, 621491.5714750437, 7814834804.309648],
        "labels": "e64ed7d055961634",
        "cloud": [
            359073,
            0.028051639866627707,
            -0.019215625846679067,
            0.6306524612533762,
            52.1922014000867,
        ],
        "stereo": [
            160284,
            0.06215715531223711,
            -0.0014083010584427288,
            0.5630744330640597,
            62.776409373362284,
        ],
        "left": 51.40190684831474,
    },
    "duo3d": {
        "truth": [1309, 230126.08709049798, 3267010230.841068],
        "labels": "705626d57dfcde0c",
        "cloud": [
            351545,
            0.008224976675198609,
            0.0041602653577056045,
            0.4349724990583506,
            61.31935883030622,
        ],
        "stereo": [
            133178,
            0.011848336888029224,
            -0.0037430871297852797,
            0.30411409491663016,
            83.09392692486747,
        ],
        "left": 59.84920489804964,
    },
    "flash_mixed": {
        "truth": [2122, 285918.8408124649, 1925860377.4859385],
        "labels": "11b8168a0cc354c2",
        "cloud": [
            363398,
            0.018568225169171188,
            -0.011566823379467663,
            0.5140965439660653,
            53.43708734408738,
        ],
        "stereo": [
            175928,
            0.03142814557825794,
            0.0012688356266546505,
            0.4619764333133399,
            65.17730738332348,
        ],
        "left": 53.20179639898679,
    },
}
"""Fingerprints (module docstring): ``flash`` and ``duo3d`` are the baseline field,
``flash_mixed`` the default mix."""


def _flash(out: Path) -> TwinDataset:
    return generate_dataset(out, "flash", 4, frames=2, scale=0.2, params=variant_params("baseline"))


@pytest.fixture(scope="module")
def flash(tmp_path_factory: pytest.TempPathFactory) -> TwinDataset:
    return _flash(tmp_path_factory.mktemp("checksum") / "flash")


def test_flash_output_is_pinned(flash: TwinDataset) -> None:
    _assert_pinned(fingerprint(flash), PINS["flash"])


def test_duo3d_output_is_pinned(tmp_path: Path) -> None:
    # Grey images and StereoBM: the other camera and matcher path.
    ds = generate_dataset(
        tmp_path / "duo3d", "duo3d", 4, frames=1, scale=1.0, params=variant_params("baseline")
    )
    _assert_pinned(fingerprint(ds), PINS["duo3d"])


def test_default_mix_output_is_pinned(tmp_path: Path) -> None:
    ds = generate_dataset(tmp_path / "mixed", "flash", 4, frames=2, scale=0.2)  # no params
    _assert_pinned(fingerprint(ds), PINS["flash_mixed"])


def test_generation_is_deterministic(flash: TwinDataset, tmp_path: Path) -> None:
    assert fingerprint(_flash(tmp_path / "again")) == fingerprint(flash)
