"""The on-disk dataset format (twin output, robot captures and ingested recordings) and its loader.

Layout (format_version 1; every path in the manifest is relative to ``OUT``)::

    OUT/manifest.json
    OUT/truth.json                   pipeline.evaluate.Truth, world frame, z up (twin only)
    OUT/frames/0000_left.png         rectified left image (RGB colour or 8-bit grey)
    OUT/frames/0000_right.png        rectified right image
    OUT/frames/0000_cloud.ply        cloud, camera frame (OpenCV: x right, y down, z forward)
    OUT/frames/0000_labels.npy       int32 label per cloud point (twin only)
    OUT/frames/0000_depth.png        16-bit truth z-depth, ``depth_scale_m`` per unit, 0 = none
    OUT/frames/0000_label.png        16-bit label image (twin only)
    OUT/frames/0000_stereo.ply       cloud reconstructed by OpenCV stereo (optional)
    OUT/frames/0000_fields.npz       a recording's other point fields per cloud point (ingest)

    OUT/joint_states.npz             joint states over time (ingested recordings, optional)

``manifest.json``: ``format_version``, ``profile`` (a twin camera, or ``recorded``), ``seed``
(null for real data), ``calibration`` (``K`` 3x3 and ``Q`` 4x4 as nested lists for the
left/right images, ``baseline_m``, ``width``, ``height``, ``grayscale``; null for a recording
without stereo images), ``cloud_downsample`` (the clouds were made from images shrunk that many
times), ``frames`` (``index``, ``cloud``, ``pose`` and ``odometry`` as 4x4 row-major
T_world_sensor, and the optional ``left``, ``right`` (null for a lidar recording),
``labels``, ``depth``, ``label_image``, ``stereo_cloud`` and ``stamp_ns``, the recording's
time of the frame in nanoseconds), ``sensor_frame`` (the recording's frame id of the clouds,
null for the twin), ``joint_states`` (path or null), ``truth`` (path or null) and ``generator``
(free-form: the twin's parameters, or where a recording came from). Label codes are those of
:mod:`pipeline.twin.labels`.

A cloud is in its sensor's frame: for the twin and stereo recordings the camera's (OpenCV: x
right, y down, z forward); for a lidar recording the lidar's (ROS: x forward, z up). ``pose``
maps it to the world either way, so the world's +z in a cloud's frame is its rough vertical.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pipeline.cloud import PointCloud, atomic_write, read_cloud
from pipeline.errors import InputFileError
from pipeline.evaluate import Truth
from pipeline.results import first_validation_error, read_json

FORMAT_VERSION = 1
MANIFEST = "manifest.json"

Matrix = list[list[float]]


def _check_shape(m: Matrix, rows: int, cols: int) -> Matrix:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (rows, cols) or not np.isfinite(a).all():
        raise ValueError(f"must be a finite {rows}x{cols} matrix, got shape {a.shape}")
    return m


class CalibrationModel(BaseModel):
    """Rectified pair calibration, pixels of the left/right images."""

    model_config = ConfigDict(extra="allow")

    K: Matrix
    Q: Matrix
    baseline_m: float = Field(gt=0.0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    grayscale: bool = False

    @field_validator("K")
    @classmethod
    def _k(cls, v: Matrix) -> Matrix:
        return _check_shape(v, 3, 3)

    @field_validator("Q")
    @classmethod
    def _q(cls, v: Matrix) -> Matrix:
        return _check_shape(v, 4, 4)


class FrameModel(BaseModel):
    model_config = ConfigDict(extra="allow")

    index: int = Field(ge=0)
    cloud: str
    left: str | None = None
    right: str | None = None
    pose: Matrix
    odometry: Matrix | None = None
    labels: str | None = None
    depth: str | None = None
    label_image: str | None = None
    stereo_cloud: str | None = None
    stamp_ns: int | None = Field(None, ge=0)

    @field_validator("pose", "odometry")
    @classmethod
    def _pose(cls, v: Matrix | None) -> Matrix | None:
        return None if v is None else _check_shape(v, 4, 4)


class Manifest(BaseModel):
    model_config = ConfigDict(extra="allow")

    format_version: int = FORMAT_VERSION
    profile: str
    seed: int | None = None
    calibration: CalibrationModel | None = None
    cloud_downsample: int = Field(1, ge=1)
    depth_scale_m: float = Field(1e-4, gt=0.0)
    frames: list[FrameModel] = Field(min_length=1)
    truth: str | None = None
    sensor_frame: str | None = None
    joint_states: str | None = None
    generator: dict[str, Any] | None = None

    @field_validator("format_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v < 1 or v > FORMAT_VERSION:
            raise ValueError(
                f"format_version {v} is not one this stalkbot reads (1..{FORMAT_VERSION})"
            )
        return v


@dataclass(frozen=True)
class Calibration:
    """K (3x3), Q (4x4), baseline (m) and size of the left/right images."""

    K: NDArray[np.float64]
    Q: NDArray[np.float64]
    baseline_m: float
    width: int
    height: int
    grayscale: bool


def _read_png(path: Path, flags: int) -> NDArray[np.generic]:
    if not path.is_file():
        raise InputFileError(path, "no such image file")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputFileError(path, "not a readable image (OpenCV could not decode it)")
    return img


def read_image(path: Path) -> NDArray[np.uint8]:
    """An 8-bit image as RGB (H, W, 3), or (H, W) if it is grey."""
    img = _read_png(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def write_image(path: Path, image: NDArray[np.generic]) -> None:
    """Write a PNG (RGB colour or grey, 8 or 16 bit), atomically."""
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputFileError(path, "OpenCV could not encode the image")
    with atomic_write(path) as f:
        f.write(buf.tobytes())


@dataclass(frozen=True)
class JointStates:
    """Joint states over time, as a recording's sensor_msgs/JointState gave them.

    Attributes:
        stamp_ns: (T,) int64 times, nanoseconds.
        names: the J joint names, in column order.
        position: (T, J) float64, rad (or m for a prismatic joint); NaN where not given.
        velocity: (T, J) float64, rad/s (or m/s); NaN where not given.
        effort: (T, J) float64, N m (or N); NaN where not given.
    """

    stamp_ns: NDArray[np.int64]
    names: tuple[str, ...]
    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    effort: NDArray[np.float64]


def write_joint_states(path: Path, js: JointStates) -> None:
    """Write joint states as an NPZ (arrays ``stamp_ns``, ``names``, ``position``,
    ``velocity``, ``effort``), atomically."""
    with atomic_write(path) as f:
        np.savez(
            f,
            stamp_ns=js.stamp_ns,
            names=np.array(js.names, dtype=str),
            position=js.position,
            velocity=js.velocity,
            effort=js.effort,
        )


def read_joint_states(path: Path) -> JointStates:
    """Joint states from :func:`write_joint_states`'s NPZ; a malformed file is an error."""
    try:
        with np.load(path, allow_pickle=False) as z:
            js = JointStates(
                z["stamp_ns"].astype(np.int64),
                tuple(str(n) for n in z["names"]),
                z["position"].astype(np.float64),
                z["velocity"].astype(np.float64),
                z["effort"].astype(np.float64),
            )
    except (OSError, ValueError, KeyError) as exc:
        raise InputFileError(path, f"not a joint states NPZ ({exc})") from exc
    shape = (len(js.stamp_ns), len(js.names))
    if any(a.shape != shape for a in (js.position, js.velocity, js.effort)):
        raise InputFileError(path, f"joint state arrays are not all {shape[0]}x{shape[1]}")
    return js


@dataclass(frozen=True)
class TwinFrame:
    """One stereo frame: its files, true pose and odometry (4x4 T_world_camera)."""

    root: Path
    entry: FrameModel
    depth_scale_m: float

    @property
    def index(self) -> int:
        return self.entry.index

    @property
    def pose(self) -> NDArray[np.float64]:
        return np.asarray(self.entry.pose, dtype=np.float64)

    @property
    def odometry(self) -> NDArray[np.float64] | None:
        o = self.entry.odometry
        return None if o is None else np.asarray(o, dtype=np.float64)

    def _path(self, rel: str) -> Path:
        return self.root / rel

    def _image(self, rel: str | None, side: str) -> NDArray[np.uint8]:
        if rel is None:
            raise InputFileError(self.root / MANIFEST, f"frame {self.index} has no {side} image")
        return read_image(self._path(rel))

    def left_image(self) -> NDArray[np.uint8]:
        return self._image(self.entry.left, "left")

    def right_image(self) -> NDArray[np.uint8]:
        return self._image(self.entry.right, "right")

    def cloud(self) -> PointCloud:
        """The cloud in the camera frame (OpenCV axes), coloured from the left image."""
        return read_cloud(self._path(self.entry.cloud))

    def labels(self) -> NDArray[np.int32]:
        """Label per point of :meth:`cloud` (codes of :mod:`pipeline.twin.labels`)."""
        if self.entry.labels is None:
            raise InputFileError(self.root / MANIFEST, f"frame {self.index} has no labels")
        p = self._path(self.entry.labels)
        if not p.is_file():
            raise InputFileError(p, "no such labels file")
        try:
            lab = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputFileError(p, f"not a numpy label array ({exc})") from exc
        return lab.astype(np.int32, copy=False)

    def stereo_cloud(self) -> PointCloud | None:
        """The cloud OpenCV stereo matching reconstructed, or None if not made."""
        if self.entry.stereo_cloud is None:
            return None
        return read_cloud(self._path(self.entry.stereo_cloud))

    def depth(self) -> NDArray[np.float32] | None:
        """Truth z-depth per left-image pixel, metres, NaN where nothing (None if absent)."""
        if self.entry.depth is None:
            return None
        raw = _read_png(self._path(self.entry.depth), cv2.IMREAD_UNCHANGED)
        d = raw.astype(np.float32) * np.float32(self.depth_scale_m)
        d[raw == 0] = np.nan
        return d

    def label_image(self) -> NDArray[np.int32] | None:
        """Label per left-image pixel (None if absent)."""
        if self.entry.label_image is None:
            return None
        return _read_png(self._path(self.entry.label_image), cv2.IMREAD_UNCHANGED).astype(np.int32)


@dataclass(frozen=True)
class TwinDataset:
    """A dataset on disk: its manifest, calibration, frames and (if any) truth."""

    root: Path
    manifest: Manifest

    @property
    def profile(self) -> str:
        return self.manifest.profile

    @property
    def seed(self) -> int | None:
        return self.manifest.seed

    @cached_property
    def calibration(self) -> Calibration:
        """The stereo calibration; an error if the dataset has none (a lidar recording)."""
        c = self.manifest.calibration
        if c is None:
            raise InputFileError(self.root / MANIFEST, "this dataset has no stereo calibration")
        return Calibration(
            np.asarray(c.K, dtype=np.float64),
            np.asarray(c.Q, dtype=np.float64),
            c.baseline_m,
            c.width,
            c.height,
            c.grayscale,
        )

    @cached_property
    def frames(self) -> list[TwinFrame]:
        return [TwinFrame(self.root, f, self.manifest.depth_scale_m) for f in self.manifest.frames]

    @cached_property
    def truth(self) -> Truth:
        """The truth (world frame, z up); an error if the dataset has none."""
        if self.manifest.truth is None:
            raise InputFileError(self.root / MANIFEST, "this dataset has no truth file")
        return Truth.read(self.root / self.manifest.truth)

    def joint_states(self) -> JointStates | None:
        """The recorded joint states, or None if the dataset has none."""
        if self.manifest.joint_states is None:
            return None
        return read_joint_states(self.root / self.manifest.joint_states)


def load_dataset(path: Path | str) -> TwinDataset:
    """Read ``path/manifest.json`` (or a manifest file given directly) and check that every
    file it lists exists. Problems raise :class:`InputFileError` naming the file."""
    p = Path(path)
    manifest_path = p if p.is_file() else p / MANIFEST
    if not p.exists():
        raise InputFileError(p, "no such dataset directory")
    data = read_json(manifest_path)
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as exc:
        raise InputFileError(
            manifest_path, f"not a dataset manifest: {first_validation_error(exc)}"
        ) from exc
    root = manifest_path.parent
    for f in manifest.frames:
        for key in ("left", "right", "cloud", "labels", "depth", "label_image", "stereo_cloud"):
            rel = getattr(f, key)
            if rel is not None and not (root / rel).is_file():
                raise InputFileError(
                    manifest_path, f"frame {f.index} lists {key} {rel!r}, which does not exist"
                )
    for key in ("truth", "joint_states"):
        rel = getattr(manifest, key)
        if rel is not None and not (root / rel).is_file():
            raise InputFileError(manifest_path, f"{key} file {rel!r} does not exist")
    return TwinDataset(root, manifest)
