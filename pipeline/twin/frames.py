"""One twin frame's sensed views and files: sensor images of rendered views, the PNGs, truth
cloud and labels, and the OpenCV stereo cloud. :mod:`pipeline.twin.generate` runs these on
worker threads; nothing here draws random numbers (the caller passes the drawn noise).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import PointCloud, atomic_write, write_cloud
from pipeline.errors import StalkbotError
from pipeline.frontend.params import BmParams, SgbmParams
from pipeline.frontend.stereo import compute_disparity, disparity_to_cloud
from pipeline.twin.cameras import CameraProfile
from pipeline.twin.dataset import FrameModel, write_image
from pipeline.twin.params import RenderParams
from pipeline.twin.render import Scene, View, render_view, sensor, shrink

F64 = NDArray[np.float64]
DEPTH_SCALE_M = 1e-4


def sensed_view(
    K: F64,
    width: int,
    height: int,
    prof: CameraProfile,
    render: RenderParams,
    scene: Scene,
    T_world_camera: F64,
    light: F64,
    noise: NDArray[np.float32] | None,
) -> tuple[View, NDArray[np.uint8]]:
    """One rendered view and its sensor image, with ``noise`` from
    :func:`pipeline.twin.render.sensor_noise`."""
    v = render_view(
        scene, K, width, height, T_world_camera, light, prof.distance_m, prof.max_range_m, render
    )
    return v, sensor(v.rgb, render, noise, prof.grayscale)


def write_frame(
    root: Path,
    e: FrameModel,
    left_img: NDArray[np.uint8],
    right_img: NDArray[np.uint8],
    left: View,
    cloud: PointCloud,
    cloud_labels: NDArray[np.int32],
) -> None:
    """Write one frame's images, truth cloud and labels."""
    write_image(root / e.left, left_img)
    write_image(root / e.right, right_img)
    write_image(root / e.depth, _depth_png(left.depth))  # type: ignore[operator]
    write_image(root / e.label_image, _label_png(left.labels))  # type: ignore[operator]
    write_cloud(cloud, root / e.cloud)
    with atomic_write(root / e.labels) as f:  # type: ignore[operator]
        np.save(f, cloud_labels, allow_pickle=False)


def write_stereo(
    root: Path,
    k: int,
    matcher: SgbmParams | BmParams,
    Qc: F64,
    max_range_m: float,
    e: FrameModel,
    left_img: NDArray[np.uint8],
    right_img: NDArray[np.uint8],
) -> None:
    """Match one frame's shrunk pair and write its stereo cloud."""
    left_small, right_small = shrink(left_img, k), shrink(right_img, k)
    disp = compute_disparity(left_small, right_small, matcher)
    sc = disparity_to_cloud(disp, left_small, Qc, max_depth_m=max_range_m)
    write_cloud(sc, root / e.stereo_cloud)  # type: ignore[operator]


def _depth_png(depth: NDArray[np.float32]) -> NDArray[np.uint16]:
    q = np.rint(np.nan_to_num(depth, nan=0.0) / DEPTH_SCALE_M)
    return np.where((q > 0) & (q < 65536), q, 0).astype(np.uint16)


def _label_png(labels: NDArray[np.int32]) -> NDArray[np.uint16]:
    if labels.max(initial=0) > 65535:
        raise StalkbotError("too many stalks for the 16-bit label image (at most 64535)")
    return labels.astype(np.uint16)
