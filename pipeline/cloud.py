"""The point cloud type every stalkbot pipeline works on, and its file formats.

A :class:`PointCloud` is ``xyz`` (N x 3 float64, metres) with optional ``rgb`` (N x 3 uint8) and
optional unit ``normals`` (N x 3 float64). It is immutable by convention: operations return new
clouds. Files: PLY (ASCII and binary, either byte order), PCD (ASCII, binary, and
binary_compressed on reading through Open3D) and NPZ (arrays ``xyz``, ``rgb``, ``normals``).

Reading is strict: a missing file, a malformed or truncated header, a body shorter than the
header promises, a cloud without x/y/z, or an empty cloud raise :class:`InputFileError` naming
the file and the problem. Points with NaN or infinite coordinates are dropped with a
:class:`NonFinitePointsWarning` that gives the count; if nothing is left, that is an error.
Writing goes to a temporary file beside the target which is renamed into place, so a crash
never leaves half a file behind (:func:`atomic_write`; :func:`atomic_directory` does the same
for a folder of files).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline import cloud_formats
from pipeline.errors import InputFileError, StalkbotError
from pipeline.o3d import open3d

if TYPE_CHECKING:
    import open3d as o3d

CLOUD_SUFFIXES = (".ply", ".pcd", ".npz")


class NonFinitePointsWarning(UserWarning):
    """Some points had NaN or infinite coordinates and were dropped on reading."""


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points in metres, with optional colour and normals, all row-aligned.

    Attributes:
        xyz: (N, 3) float64 coordinates in metres, in whatever frame the caller states.
        rgb: (N, 3) uint8 colours, or None.
        normals: (N, 3) float64 unit normals, or None.
    """

    xyz: NDArray[np.float64]
    rgb: NDArray[np.uint8] | None = None
    normals: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        xyz = np.ascontiguousarray(self.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
        object.__setattr__(self, "xyz", xyz)
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != xyz.shape:
                raise ValueError(f"rgb must have shape {xyz.shape}, got {rgb.shape}")
            if rgb.dtype != np.uint8:
                if np.issubdtype(rgb.dtype, np.floating) and rgb.size and rgb.max() <= 1.0:
                    rgb = np.round(rgb * 255.0)
                rgb = np.clip(rgb, 0, 255).astype(np.uint8)
            object.__setattr__(self, "rgb", np.ascontiguousarray(rgb))
        if self.normals is not None:
            normals = np.ascontiguousarray(self.normals, dtype=np.float64)
            if normals.shape != xyz.shape:
                raise ValueError(f"normals must have shape {xyz.shape}, got {normals.shape}")
            object.__setattr__(self, "normals", normals)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def has_rgb(self) -> bool:
        return self.rgb is not None

    @property
    def has_normals(self) -> bool:
        return self.normals is not None

    def select(self, index: ArrayLike) -> PointCloud:
        """The points at ``index`` (an integer index array or a boolean mask), fields kept."""
        idx = np.asarray(index)
        return PointCloud(
            self.xyz[idx],
            None if self.rgb is None else self.rgb[idx],
            None if self.normals is None else self.normals[idx],
        )

    def with_normals(self, normals: ArrayLike | None) -> PointCloud:
        return PointCloud(self.xyz, self.rgb, None if normals is None else np.asarray(normals))

    def with_rgb(self, rgb: ArrayLike | None) -> PointCloud:
        return PointCloud(self.xyz, None if rgb is None else np.asarray(rgb), self.normals)

    def transformed(self, transform: ArrayLike) -> PointCloud:
        """This cloud mapped by a rigid 4x4 ``transform`` (points and normals)."""
        t = np.asarray(transform, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"transform must be 4x4, got {t.shape}")
        normals = None if self.normals is None else apply_rigid(self.normals, t, rotate_only=True)
        return PointCloud(apply_rigid(self.xyz, t), self.rgb, normals)

    @staticmethod
    def concatenate(clouds: Sequence[PointCloud]) -> PointCloud:
        """All points of ``clouds`` in order; colour/normals kept only if every cloud has them."""
        if not clouds:
            return PointCloud(np.empty((0, 3)))
        xyz = np.concatenate([c.xyz for c in clouds])
        rgb = (
            np.concatenate([c.rgb for c in clouds])  # type: ignore[misc]
            if all(c.rgb is not None for c in clouds)
            else None
        )
        normals = (
            np.concatenate([c.normals for c in clouds])  # type: ignore[misc]
            if all(c.normals is not None for c in clouds)
            else None
        )
        return PointCloud(xyz, rgb, normals)

    def to_open3d(self) -> o3d.geometry.PointCloud:
        o3d = open3d()
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz))
        if self.rgb is not None:
            pcd.colors = o3d.utility.Vector3dVector(self.rgb.astype(np.float64) / 255.0)
        if self.normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(self.normals)
        return pcd

    @staticmethod
    def from_open3d(pcd: o3d.geometry.PointCloud) -> PointCloud:
        return PointCloud(*cloud_formats.arrays_from_open3d(pcd))


# ---------------------------------------------------------------------------------------------
# Reading


def read_cloud(path: str | os.PathLike[str]) -> PointCloud:
    """Read a PLY, PCD or NPZ cloud, strictly (see the module docstring for what is refused)."""
    p = Path(path)
    if not p.exists():
        raise InputFileError(p, "no such file")
    if p.is_dir():
        raise InputFileError(p, "is a directory, not a point cloud file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".ply":
            arrays = cloud_formats.read_ply(p)
        elif suffix == ".pcd":
            arrays = cloud_formats.read_pcd(p)
        elif suffix == ".npz":
            arrays = cloud_formats.read_npz(p)
        else:
            raise InputFileError(
                p, f"unknown point cloud format {suffix!r}; use one of {', '.join(CLOUD_SUFFIXES)}"
            )
    except PermissionError as exc:
        raise InputFileError(p, "permission denied") from exc
    except (OSError, EOFError) as exc:
        raise InputFileError(p, f"could not be read ({exc})") from exc
    try:
        cloud = PointCloud(*arrays)
    except ValueError as exc:  # rows that do not line up (an NPZ's arrays of different lengths)
        raise InputFileError(p, str(exc)) from exc
    return _finite_or_fail(p, cloud)


def _finite_or_fail(path: Path, cloud: PointCloud) -> PointCloud:
    if len(cloud) == 0:
        raise InputFileError(path, "the cloud has no points")
    finite = np.isfinite(cloud.xyz).all(axis=1)
    dropped = int(len(cloud) - finite.sum())
    if dropped == len(cloud):
        raise InputFileError(path, f"all {dropped} points have NaN or infinite coordinates")
    if dropped:
        warnings.warn(
            f"{path}: dropped {dropped} of {len(cloud)} points with NaN or infinite coordinates",
            NonFinitePointsWarning,
            stacklevel=3,
        )
        cloud = cloud.select(finite)
    if cloud.normals is not None:
        bad = ~np.isfinite(cloud.normals).all(axis=1)
        if bad.any():
            normals = cloud.normals.copy()
            normals[bad] = 0.0
            cloud = cloud.with_normals(normals)
    return cloud


# ---------------------------------------------------------------------------------------------
# Writing


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only if the block succeeds.

    Used for every file stalkbot writes, so an interrupted write never leaves half a file.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise StalkbotError(f"{target}: directory {directory} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        # mkstemp makes the file private (0600); data files are meant to be shared.
        os.chmod(tmp, 0o644)
        with os.fdopen(fd, mode) as f:
            yield f  # type: ignore[misc]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_directory(out: str | os.PathLike[str], what: str = "folder") -> Iterator[Path]:
    """A fresh temporary folder beside ``out`` to write ``what`` (a dataset, an export) into;
    renamed onto ``out`` (which must not exist or be an empty folder) only if the block
    succeeds, removed otherwise, so the folder appears whole or not at all."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StalkbotError(f"{out} already exists and is not an empty folder; choose a new one")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise StalkbotError(f"{out}: its parent folder {parent} does not exist")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=parent))
    except OSError as exc:
        raise StalkbotError(f"{out}: cannot create the {what} there ({exc.strerror})") from exc
    try:
        yield tmp
        tmp.chmod(0o755)  # mkdtemp's folder is private; data folders are meant to be shared
        # rename(2) replaces an empty folder, so an empty OUT is taken over in one step
        tmp.rename(out)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StalkbotError(f"{out}: could not write the {what} ({exc})") from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_cloud(cloud: PointCloud, path: str | os.PathLike[str], *, binary: bool = True) -> Path:
    """Write ``cloud`` as PLY, PCD or NPZ (by suffix), atomically. Returns the path written."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise StalkbotError(
            f"{p}: unknown point cloud format {suffix!r}; use one of {', '.join(CLOUD_SUFFIXES)}"
        )
    arrays = cloud_formats.CloudArrays(cloud.xyz, cloud.rgb, cloud.normals)
    try:
        with atomic_write(p) as f:
            if suffix == ".ply":
                cloud_formats.write_ply(arrays, f, binary)
            elif suffix == ".pcd":
                cloud_formats.write_pcd(arrays, f, binary)
            else:
                arrays = {"xyz": cloud.xyz}
                if cloud.rgb is not None:
                    arrays["rgb"] = cloud.rgb
                if cloud.normals is not None:
                    arrays["normals"] = cloud.normals
                np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
    except PermissionError as exc:
        raise StalkbotError(f"{p}: permission denied") from exc
    return p


CAMERA_UP = (0.0, -1.0, 0.0)
"""The vertical of a level camera in its own frame (OpenCV axes: y points down, SPEC 2)."""
WORLD_UP = (0.0, 0.0, 1.0)
"""The vertical of a world or robot frame (+z up, SPEC 2)."""


def apply_rigid(
    xyz: ArrayLike, transform: ArrayLike, *, rotate_only: bool = False
) -> NDArray[np.float64]:
    """(N, 3) points (or with ``rotate_only`` directions) mapped by a rigid 4x4 ``transform``.

    einsum, not ``xyz @ R.T``: an (N, 3) x (3, 3) matmul goes through multithreaded BLAS,
    which spends several times the CPU of this plain loop, and is slower still on a busy
    machine.
    """
    t = np.asarray(transform, dtype=np.float64)
    out = np.einsum("nj,ij->ni", np.asarray(xyz, dtype=np.float64), t[:3, :3])
    return out if rotate_only else out + t[:3, 3]


def parse_vector(text: str, name: str = "vector") -> NDArray[np.float64]:
    """Parse ``"x,y,z"`` (as given on a command line) into a float array of 3."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError as exc:
        raise StalkbotError(f"{name} must be three numbers like 0,0,1; got {text!r}") from exc
    if values.shape != (3,):
        raise StalkbotError(f"{name} must be three numbers like 0,0,1; got {text!r}")
    if not np.isfinite(values).all():
        raise StalkbotError(f"{name} must be three finite numbers like 0,0,1; got {text!r}")
    return values
