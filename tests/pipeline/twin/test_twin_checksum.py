"""Pinned twin output: the same seed must keep giving the same data, bit for bit.

Speed work on the generator (rendering, texturing, writing, threading) must not change what it
makes. These tests pin sha256 checksums of ``truth.json`` and of decoded data (cloud xyz/rgb
arrays, image pixels), not of PLY/PNG files, so a writer change that keeps the data passes.
The checksums were taken with the generator before the speed work (and are the same after);
they hold for the installed numpy/Open3D/OpenCV versions. If a dependency upgrade changes them,
check the twin's quality figures (``stalkbot bench twin``) before re-pinning.

They are pinned per CPU level: numpy's SIMD kernels (sin, exp, power...) and OpenBLAS's differ
in the last bits between a CPU with AVX-512 (numpy's ``X86_V4``) and one without
(``X86_V3``), and a float32 render then differs in a few pixels. Seen: the same commit on a
fresh machine without AVX-512 (numpy 2.4.6, OpenCV 5.1.0.95, Open3D 0.20.0; the first pins'
versions were not recorded) gave identical labels and every other checksum different. A
machine of a level with no pins skips these tests with that reason; take its checksums with
``_digest`` and add them.

``flash`` and ``duo3d`` are the field before the hard cases of issue 16 (variant ``baseline``):
the hard cases draw from their own streams, so with them off the output is still the one pinned
before they existed. ``flash_mixed`` pins the default mix.
"""

import hashlib
import platform
from pathlib import Path

import numpy as np
import pytest

from pipeline.twin import generate_dataset, variant_params
from pipeline.twin.dataset import TwinDataset

pytestmark = pytest.mark.slow


def _sha(*arrays: np.ndarray) -> str:
    """The first 16 hex digits of the sha256 of the arrays' dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _digest(ds: TwinDataset) -> dict[str, str]:
    """Checksums of the truth and of one frame's decoded outputs."""
    f = ds.frames[-1]
    cloud, stereo = f.cloud(), f.stereo_cloud()
    assert stereo is not None and cloud.rgb is not None and stereo.rgb is not None
    return {
        "truth": hashlib.sha256((ds.root / "truth.json").read_bytes()).hexdigest()[:16],
        "cloud": _sha(cloud.xyz, cloud.rgb),
        "labels": _sha(f.labels()),
        "stereo": _sha(stereo.xyz, stereo.rgb),
        "left": _sha(f.left_image()),
    }


PINS: dict[str, dict[str, dict[str, str]]] = {
    "X86_V4": {
        "flash": {
            "truth": "dc8033309af5a022",
            "cloud": "446438361149b922",
            "labels": "e64ed7d055961634",
            "stereo": "40e4d76eddf0e62d",
            "left": "64e4074cfbb48121",
        },
        "duo3d": {
            "truth": "7796eea0ecb5d5a1",
            "cloud": "c2661e43b2ae600a",
            "labels": "705626d57dfcde0c",
            "stereo": "d8a319e47316332d",
            "left": "6142ee1023753325",
        },
        "flash_mixed": {
            "truth": "c399a3d7c48b0217",
            "cloud": "1ed6278f99fdef3c",
            "labels": "11b8168a0cc354c2",
            "stereo": "719306b67bbbaa9f",
            "left": "c19937518eadb16e",
        },
    },
    "X86_V3": {
        "flash": {
            "truth": "a59f59767d3362ff",
            "cloud": "500663fd9ce79aac",
            "labels": "e64ed7d055961634",
            "stereo": "81157208f38a09ab",
            "left": "2b74bf84896966b6",
        },
        "duo3d": {
            "truth": "7796eea0ecb5d5a1",
            "cloud": "237cf986b521910d",
            "labels": "705626d57dfcde0c",
            "stereo": "c54a9f1429fd9a22",
            "left": "94a745ac7c2dab89",
        },
        "flash_mixed": {
            "truth": "1bc7b9c877706951",
            "cloud": "1f08d96f3761748e",
            "labels": "11b8168a0cc354c2",
            "stereo": "6ba3897c0cee0d1c",
            "left": "0e5460c5118b385a",
        },
    },
}
"""Checksums by CPU level (module docstring): ``flash`` and ``duo3d`` are the baseline
field, ``flash_mixed`` the default mix."""


def _cpu_level() -> str:
    """The highest x86-64 level numpy dispatches its kernels at (``X86_V4``, ``X86_V3``...),
    or the machine's architecture elsewhere."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as found
    except ImportError:  # another numpy layout: no level, so no pins
        return platform.machine()
    for level in ("X86_V4", "X86_V3", "X86_V2"):
        if found.get(level):
            return level
    return platform.machine()


def _pinned(name: str) -> dict[str, str]:
    level = _cpu_level()
    if level not in PINS:
        pytest.skip(f"no twin checksums pinned for CPU level {level} (module docstring)")
    return PINS[level][name]


def _flash(out: Path) -> TwinDataset:
    return generate_dataset(out, "flash", 4, frames=2, scale=0.2, params=variant_params("baseline"))


@pytest.fixture(scope="module")
def flash(tmp_path_factory: pytest.TempPathFactory) -> TwinDataset:
    return _flash(tmp_path_factory.mktemp("checksum") / "flash")


def test_flash_output_is_pinned(flash: TwinDataset) -> None:
    assert _digest(flash) == _pinned("flash")


def test_duo3d_output_is_pinned(tmp_path: Path) -> None:
    # Grey images and StereoBM: the other camera and matcher path.
    ds = generate_dataset(
        tmp_path / "duo3d", "duo3d", 4, frames=1, scale=1.0, params=variant_params("baseline")
    )
    assert _digest(ds) == _pinned("duo3d")


def test_default_mix_output_is_pinned(tmp_path: Path) -> None:
    ds = generate_dataset(tmp_path / "mixed", "flash", 4, frames=2, scale=0.2)  # no params
    assert _digest(ds) == _pinned("flash_mixed")


def test_generation_is_deterministic(flash: TwinDataset, tmp_path: Path) -> None:
    assert _digest(_flash(tmp_path / "again")) == _digest(flash)
