"""sensor_msgs/Image, CompressedImage and CameraInfo from a recording: pixels as numpy arrays and
a stereo pair's rectification and reprojection.

Images come out as the stereo front end takes them (:mod:`pipeline.frontend.stereo`): (H, W, 3)
uint8 RGB or (H, W) grey, uint8 or uint16. Raw encodings: ``mono8``, ``mono16``, ``rgb8``,
``bgr8``, ``rgba8``, ``bgra8``, ``8UC1``/``8UC3``/``16UC1`` and the four 8-bit Bayer mosaics
(demosaiced as ``cv_bridge`` does), with any row padding (``step``) and either byte order.
Compressed images are decoded by OpenCV (JPEG, PNG, ...).

A pair's two CameraInfo messages give each camera's K, D, R and P (ROS's ``camera_info``):
rectification maps come from ``cv2.initUndistortRectifyMap(K, D, R, P)`` (fisheye for the
``equidistant`` model), and the reprojection matrix Q is built from the rectified projections as
``cv2.stereoRectify`` builds it, the baseline being ``-P_right[0, 3] / P_right[0, 0]``. An image
whose size is not its CameraInfo's is an error naming the message.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import StalkbotError

RAW_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "mono16": ("u2", 1),
    "16UC1": ("u2", 1),
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "8UC3": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "bayer_rggb8": ("u1", 1),
    "bayer_bggr8": ("u1", 1),
    "bayer_gbrg8": ("u1", 1),
    "bayer_grbg8": ("u1", 1),
}
"""Encoding -> (numpy type, channels)."""

_TO_RGB = {
    "bgr8": cv2.COLOR_BGR2RGB,
    "8UC3": cv2.COLOR_BGR2RGB,  # OpenCV's own order, as cv_bridge takes it
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    # OpenCV names a Bayer pattern by its second row's first two pixels: cv_bridge's mapping.
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}


def decode_image(msg: Any, where: str) -> NDArray[Any]:
    """A sensor_msgs/Image as RGB (H, W, 3) uint8 or grey (H, W) uint8/uint16."""
    encoding = str(msg.encoding)
    if encoding not in RAW_ENCODINGS:
        raise StalkbotError(
            f"{where}: image encoding {encoding!r} is not supported; use one of "
            f"{', '.join(RAW_ENCODINGS)} (or a CompressedImage)"
        )
    code, channels = RAW_ENCODINGS[encoding]
    dtype = np.dtype((">" if msg.is_bigendian else "<") + code)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    if h <= 0 or w <= 0:
        raise StalkbotError(f"{where}: the image is {w}x{h}")
    if step < row:
        raise StalkbotError(f"{where}: step {step} is less than a row of {encoding} ({row} bytes)")
    data = msg.data
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    if buf.nbytes < (h - 1) * step + row:
        raise StalkbotError(
            f"{where}: the data has {buf.nbytes} bytes; a {w}x{h} {encoding} image with rows "
            f"{step} bytes apart needs {(h - 1) * step + row}"
        )
    shape = (h, w, channels) if channels > 1 else (h, w)
    strides = (step, channels * dtype.itemsize, dtype.itemsize)[: len(shape)]
    img = np.ndarray(shape, dtype=dtype, buffer=buf, strides=strides)
    img = np.ascontiguousarray(img.astype(dtype.newbyteorder("="), copy=False))
    if encoding in _TO_RGB:
        img = cv2.cvtColor(img, _TO_RGB[encoding])
    return img


def decode_compressed(msg: Any, where: str) -> NDArray[Any]:
    """A sensor_msgs/CompressedImage (JPEG, PNG, ...) as RGB or grey, like :func:`decode_image`."""
    data = msg.data
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise StalkbotError(
            f"{where}: OpenCV could not decode the {msg.format or 'compressed'} image "
            f"({buf.size} bytes)"
        )
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def to_uint8_pair(
    left: NDArray[Any], right: NDArray[Any]
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """A pair as 8 bits for matching and PNGs: 16-bit images are scaled together, the pair's
    brightest pixel to 255 (a 12-bit camera in mono16 would be nearly black shifted by 8)."""
    if left.dtype == np.uint8 and right.dtype == np.uint8:
        return left, right
    top = float(max(left.max(initial=0), right.max(initial=0), 1))
    scale = 255.0 / top
    return (
        np.clip(left * scale, 0, 255).astype(np.uint8),
        np.clip(right * scale, 0, 255).astype(np.uint8),
    )


def _field(msg: Any, name: str) -> NDArray[np.float64]:
    """A CameraInfo matrix field: ROS 2 spells them ``k``, ``d``..., ROS 1 ``K``, ``D``..."""
    value = getattr(msg, name.lower(), None)
    if value is None:
        value = getattr(msg, name.upper())
    return np.asarray(value, dtype=np.float64)


@dataclass(frozen=True)
class CameraModel:
    """One camera's sensor_msgs/CameraInfo."""

    width: int
    height: int
    K: NDArray[np.float64]
    D: NDArray[np.float64]
    R: NDArray[np.float64]
    P: NDArray[np.float64]
    distortion_model: str

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height


def camera_model(msg: Any, where: str) -> CameraModel:
    """A CameraInfo message as a :class:`CameraModel`; a malformed one is an error."""
    try:
        K = _field(msg, "K").reshape(3, 3)
        R = _field(msg, "R").reshape(3, 3)
        P = _field(msg, "P").reshape(3, 4)
        D = _field(msg, "D").reshape(-1)
    except ValueError as exc:
        raise StalkbotError(f"{where}: a malformed CameraInfo ({exc})") from exc
    w, h = int(msg.width), int(msg.height)
    if w <= 0 or h <= 0 or K[0, 0] <= 0 or P[0, 0] <= 0:
        raise StalkbotError(
            f"{where}: the CameraInfo is not a calibration (size {w}x{h}, fx {K[0, 0]:g}, "
            f"P fx {P[0, 0]:g}); the camera was not calibrated when this was recorded"
        )
    return CameraModel(w, h, K, D, R, P, str(msg.distortion_model or "plumb_bob"))


def check_size(image: NDArray[Any], camera: CameraModel, where: str, info_topic: str) -> None:
    """An error if ``image`` is not the size its CameraInfo says."""
    h, w = image.shape[:2]
    if (w, h) != camera.size:
        raise StalkbotError(
            f"{where}: the image is {w}x{h} but its CameraInfo ({info_topic}) says "
            f"{camera.width}x{camera.height}"
        )


def _maps(cam: CameraModel) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    new_k = cam.P[:, :3]
    if cam.distortion_model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(
            cam.K, cam.D[:4], cam.R, new_k, cam.size, cv2.CV_32FC1
        )
    return cv2.initUndistortRectifyMap(cam.K, cam.D, cam.R, new_k, cam.size, cv2.CV_32FC1)


def needs_rectification(cam: CameraModel) -> bool:
    """False for a camera whose images are already rectified: no distortion, identity R and
    P's intrinsics equal to K."""
    return not (
        not np.any(cam.D)
        and np.allclose(cam.R, np.eye(3))
        and np.allclose(cam.P[:, :3], cam.K, atol=1e-6)
    )


@dataclass(frozen=True)
class StereoRig:
    """A stereo pair from its two CameraInfo messages: rectified intrinsics ``K`` (the left
    P's), the reprojection ``Q``, the baseline, the size, and the maps that rectify raw images
    (None when the images are already rectified)."""

    K: NDArray[np.float64]
    Q: NDArray[np.float64]
    baseline_m: float
    width: int
    height: int
    maps: tuple[tuple[NDArray[np.float32], NDArray[np.float32]], ...] | None

    def rectify(self, left: NDArray[Any], right: NDArray[Any]) -> tuple[NDArray[Any], ...]:
        if self.maps is None:
            return left, right
        return tuple(
            cv2.remap(img, mx, my, cv2.INTER_LINEAR)
            for img, (mx, my) in zip((left, right), self.maps, strict=True)
        )


def stereo_rig(
    left: CameraModel, right: CameraModel, *, rectify: bool | None, where: str
) -> StereoRig:
    """The rig of a left and a right camera; ``rectify``: True/False to force, None to decide
    from the CameraInfo (:func:`needs_rectification`)."""
    if left.size != right.size:
        raise StalkbotError(
            f"{where}: the left camera is {left.width}x{left.height} and the right "
            f"{right.width}x{right.height}; a stereo pair has one size"
        )
    fx, fx_r = left.P[0, 0], right.P[0, 0]
    tx = right.P[0, 3] / fx_r
    if not tx < 0:
        side = "the topics may be swapped" if tx > 0 else "it has no baseline"
        raise StalkbotError(
            f"{where}: the right camera's P[0,3] is {right.P[0, 3]:g}, not negative ({side}); "
            "P[0,3] = -fx * baseline for the right camera of a rectified pair"
        )
    if not np.isclose(fx, fx_r, rtol=1e-3) or not np.isclose(left.P[1, 2], right.P[1, 2]):
        raise StalkbotError(
            f"{where}: the left and right P do not describe one rectified pair (fx "
            f"{fx:g} vs {fx_r:g}, cy {left.P[1, 2]:g} vs {right.P[1, 2]:g})"
        )
    cx, cy, cx_r = left.P[0, 2], left.P[1, 2], right.P[0, 2]
    # cv2.stereoRectify's Q, with Tx = P_right[0, 3] / fx the right camera's x offset.
    Q = np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, fx],
            [0.0, 0.0, -1.0 / tx, (cx - cx_r) / tx],
        ]
    )
    do = (needs_rectification(left) or needs_rectification(right)) if rectify is None else rectify
    maps = (_maps(left), _maps(right)) if do else None
    return StereoRig(left.P[:, :3].copy(), Q, float(-tx), left.width, left.height, maps)
