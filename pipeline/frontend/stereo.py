"""Stereo matching: rectified image pair -> disparity map -> coloured point cloud (thesis 6.1.2).

Images are numpy arrays, (H, W, 3) uint8 **RGB** (the order :class:`PointCloud` stores; use
:func:`read_image`, which converts OpenCV's BGR) or (H, W) uint8 grey. The pair must already be
rectified (see :func:`pipeline.frontend.calibration.rectify_pair`).

Disparity maps are float32, in pixels of the LEFT image at the full input resolution, NaN where
no valid match was found, whatever downsampling the matcher used inside.

Colour pairs go through OpenCV's StereoSGBM (:class:`~pipeline.frontend.params.SgbmParams`),
the grey DUO3D pairs of chapter 5 through StereoBM (:class:`~pipeline.frontend.params.BmParams`).
On top of OpenCV's own checks the SGBM path can run a left-right consistency check against a
right-view matcher and fill small holes inside consistent surfaces only (never across depth
jumps), which raises coverage without inventing depth; see
:class:`~pipeline.frontend.params.SgbmParams`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import PointCloud
from pipeline.errors import InputFileError, StalkbotError
from pipeline.frontend.params import BmParams, SgbmParams

_MODES = {
    "sgbm": cv2.StereoSGBM_MODE_SGBM,
    "hh": cv2.StereoSGBM_MODE_HH,
    "3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
    "hh4": cv2.StereoSGBM_MODE_HH4,
}


def read_image(path: str | os.PathLike[str], *, grey: bool = False) -> NDArray[np.uint8]:
    """Read an image file as RGB (H, W, 3) uint8, or (H, W) grey with ``grey=True``."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(p, "no such image file")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise InputFileError(p, "not a readable image (OpenCV could not decode it)")
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _check_pair(left: NDArray[np.generic], right: NDArray[np.generic]) -> None:
    if left.ndim not in (2, 3) or (left.ndim == 3 and left.shape[2] not in (1, 3)):
        raise StalkbotError(f"left image must be HxW or HxWx3, got shape {left.shape}")
    if left.shape != right.shape:
        raise StalkbotError(
            f"left and right images differ in size: {left.shape[1]}x{left.shape[0]} vs "
            f"{right.shape[1]}x{right.shape[0]} (a rectified pair has equal sizes)"
        )
    if left.shape[0] < 8 or left.shape[1] < 8:
        raise StalkbotError(f"images are too small to match: {left.shape[1]}x{left.shape[0]}")


def _as_uint8(img: NDArray[np.generic]) -> NDArray[np.uint8]:
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if np.issubdtype(img.dtype, np.floating) and img.size and float(np.nanmax(img)) <= 1.0:
        img = img * 255.0
    return np.clip(np.nan_to_num(img), 0, 255).astype(np.uint8)


def _grey(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _scaled_range(min_d: int, num_d: int, f: int) -> tuple[int, int]:
    lo = int(np.floor(min_d / f))
    span = int(np.ceil((min_d + num_d) / f)) - lo
    return lo, max(16, int(np.ceil(span / 16.0)) * 16)


def _sgbm(params: SgbmParams, min_d: int, num_d: int, channels: int) -> cv2.StereoSGBM:
    b = params.block_size
    p1 = params.p1 if params.p1 is not None else 8 * channels * b * b
    p2 = params.p2 if params.p2 is not None else 32 * channels * b * b
    return cv2.StereoSGBM_create(
        minDisparity=min_d,
        numDisparities=num_d,
        blockSize=b,
        P1=p1,
        P2=max(p2, p1 + 1),
        disp12MaxDiff=params.disp12_max_diff,
        preFilterCap=params.pre_filter_cap,
        uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=params.speckle_window_size,
        speckleRange=params.speckle_range,
        mode=_MODES[params.mode],
    )


def _match(
    matcher: cv2.StereoMatcher,
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    min_d: int,
    num_d: int,
    pad: bool,
) -> NDArray[np.float32]:
    """Run ``matcher``; float32 disparity in pixels of ``left``, NaN invalid.

    OpenCV cannot match the leftmost ``min_d + num_d`` columns; with ``pad`` the pair is padded
    on the left so those columns are searched over the disparities the right view does cover.
    """
    border = max(0, min_d + num_d) if pad else 0
    if border:
        widths = ((0, 0), (border, 0)) + (((0, 0),) if left.ndim == 3 else ())
        left = np.pad(left, widths, mode="edge")
        right = np.pad(right, widths, mode="edge")
    raw = matcher.compute(left, right)
    disp = raw[:, border:].astype(np.float32) / 16.0
    disp[raw[:, border:] < min_d * 16] = np.nan
    return disp


def _lr_consistency(
    disp_l: NDArray[np.float32], disp_r: NDArray[np.float32], max_diff: float
) -> NDArray[np.float32]:
    """Invalidate left disparities the right view contradicts (right disparity is positive,
    indexed at x - d)."""
    w = disp_l.shape[1]
    ys, xs = np.nonzero(np.isfinite(disp_l))
    xr = np.rint(xs - disp_l[ys, xs]).astype(np.int64)
    inside = (xr >= 0) & (xr < w)
    ok = np.zeros(ys.shape, dtype=bool)
    dr = disp_r[ys[inside], xr[inside]]
    ok[inside] = np.abs(dr - disp_l[ys[inside], xs[inside]]) <= max_diff
    out = disp_l.copy()
    out[ys[~ok], xs[~ok]] = np.nan
    return out


def _fill_rows(disp: NDArray[np.float32], max_px: int, max_jump: float) -> NDArray[np.float32]:
    """Fill horizontal gaps of at most ``max_px`` pixels whose two ends agree within
    ``max_jump`` pixels, by linear interpolation; gaps at depth jumps stay invalid."""
    out = disp.copy()
    valid = np.isfinite(disp)
    w = disp.shape[1]
    flat = disp.reshape(-1)
    idx = np.where(valid, np.arange(w)[None, :], -1)
    prev = np.maximum.accumulate(idx, axis=1)
    idx_n = np.where(valid, np.arange(w)[None, :], w)
    nxt = np.minimum.accumulate(idx_n[:, ::-1], axis=1)[:, ::-1]
    hole = ~valid & (prev >= 0) & (nxt < w) & (nxt - prev - 1 <= max_px)
    ys, xs = np.nonzero(hole)
    if ys.size == 0:
        return out
    p, q = prev[ys, xs], nxt[ys, xs]
    dp, dq = flat[ys * w + p], flat[ys * w + q]
    ok = np.abs(dp - dq) <= max_jump
    t = (xs - p) / (q - p)
    out[ys[ok], xs[ok]] = (dp + (dq - dp) * t)[ok]
    return out


def compute_disparity(
    left: NDArray[np.generic], right: NDArray[np.generic], params: SgbmParams | BmParams
) -> NDArray[np.float32]:
    """Disparity of a rectified pair: float32, pixels of the LEFT image at full input
    resolution, NaN where invalid. :class:`SgbmParams` -> StereoSGBM, :class:`BmParams` ->
    StereoBM (grey)."""
    left_u, right_u = _as_uint8(np.asarray(left)), _as_uint8(np.asarray(right))
    _check_pair(left_u, right_u)
    full_h, full_w = left_u.shape[:2]
    f = params.downsample
    if f > 1:
        size = (max(8, full_w // f), max(8, full_h // f))
        left_u = cv2.resize(left_u, size, interpolation=cv2.INTER_AREA)
        right_u = cv2.resize(right_u, size, interpolation=cv2.INTER_AREA)
    min_d, num_d = _scaled_range(params.min_disparity, params.num_disparities, f)

    if isinstance(params, BmParams):
        lg, rg = _grey(left_u), _grey(right_u)
        bm = cv2.StereoBM_create(numDisparities=num_d, blockSize=params.block_size)
        bm.setMinDisparity(min_d)
        bm.setPreFilterCap(params.pre_filter_cap)
        bm.setTextureThreshold(params.texture_threshold)
        bm.setUniquenessRatio(params.uniqueness_ratio)
        bm.setSpeckleWindowSize(params.speckle_window_size)
        bm.setSpeckleRange(params.speckle_range)
        bm.setDisp12MaxDiff(params.disp12_max_diff)
        disp = _match(bm, lg, rg, min_d, num_d, params.pad_left)
    else:
        if not params.match_colour:
            left_u, right_u = _grey(left_u), _grey(right_u)
        channels = 1 if left_u.ndim == 2 else 3
        matcher = _sgbm(params, min_d, num_d, channels)
        if params.lr_check:
            # Right-view disparities: match the mirrored pair, then mirror back. The two
            # matches are independent and OpenCV releases the GIL, so they run side by side.
            right_matcher = _sgbm(params, min_d, num_d, channels)
            with ThreadPoolExecutor(max_workers=1) as pool:
                right_job = pool.submit(
                    _match,
                    right_matcher,
                    np.ascontiguousarray(right_u[:, ::-1]),
                    np.ascontiguousarray(left_u[:, ::-1]),
                    min_d,
                    num_d,
                    params.pad_left,
                )
                disp = _match(matcher, left_u, right_u, min_d, num_d, params.pad_left)
                disp_r = right_job.result()[:, ::-1]
            disp = _lr_consistency(disp, disp_r, params.lr_max_diff_px / f)
        else:
            disp = _match(matcher, left_u, right_u, min_d, num_d, params.pad_left)
        if params.fill_max_px:
            disp = _fill_rows(disp, max(1, params.fill_max_px // f), params.fill_max_jump_px / f)

    if f > 1:
        disp = cv2.resize(disp, (full_w, full_h), interpolation=cv2.INTER_NEAREST) * float(f)
    return disp.astype(np.float32, copy=False)


def disparity_to_cloud(
    disparity: NDArray[np.floating],
    left_image: NDArray[np.generic],
    Q: NDArray[np.floating],
    *,
    max_depth_m: float | None = None,
) -> PointCloud:
    """Reproject a disparity map with the 4x4 ``Q`` (from stereoRectify) to a coloured cloud.

    Points are in the rectified left camera frame (OpenCV axes: x right, y down, z forward),
    metres if ``Q`` was built with metres. Colour comes from ``left_image`` (RGB, or grey
    replicated). Invalid (NaN or non-positive) disparities, points behind the camera or beyond
    ``max_depth_m`` are dropped.
    """
    disp = np.asarray(disparity, dtype=np.float64)
    q = np.asarray(Q, dtype=np.float64)
    if q.shape != (4, 4):
        raise StalkbotError(f"Q must be a 4x4 matrix, got shape {q.shape}")
    if disp.ndim != 2:
        raise StalkbotError(f"disparity must be a 2-D map, got shape {disp.shape}")
    img = _as_uint8(np.asarray(left_image))
    if img.shape[:2] != disp.shape:
        raise StalkbotError(
            f"left image is {img.shape[1]}x{img.shape[0]} but the disparity map is "
            f"{disp.shape[1]}x{disp.shape[0]}"
        )
    ys, xs = np.nonzero(np.isfinite(disp) & (disp > 0))
    d = disp[ys, xs]
    hom = np.einsum("ij,kj->ik", np.column_stack([xs, ys, d, np.ones_like(d)]), q)
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = hom[:, :3] / hom[:, 3:4]
    keep = np.isfinite(xyz).all(axis=1) & (xyz[:, 2] > 0)
    if max_depth_m is not None:
        keep &= xyz[:, 2] <= max_depth_m
    ys, xs, xyz = ys[keep], xs[keep], xyz[keep]
    rgb = img[ys, xs]
    if rgb.ndim == 1:
        rgb = np.repeat(rgb[:, None], 3, axis=1)
    return PointCloud(xyz, rgb)
