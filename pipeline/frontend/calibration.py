"""Stereo calibration from chessboard pairs, rectification, and the calibration file format.

:func:`calibrate_stereo` detects the board (``findChessboardCorners`` + ``cornerSubPix``) in each
left/right pair, calibrates each camera, then ``stereoCalibrate`` and ``stereoRectify``. Pairs
where the board is not found in both views, or whose reprojection error is far above the rest,
are rejected and reported.

A :class:`StereoCalibration` (K1, D1, K2, D2, R, T, R1, R2, P1, P2, Q, image size, RMS) is
stored as JSON. :func:`load_calibration` also accepts a camera that already delivers rectified
images, described by its intrinsics ``K`` and ``baseline_m`` (as the digital twin's
``manifest.json`` does, either at the top level or under a ``"calibration"`` key); it becomes a
calibration with no distortion and identity rectification.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pipeline.cloud import atomic_write
from pipeline.errors import InputFileError, StalkbotError

Matrix = list[list[float]]


class CalibrationParams(BaseModel):
    """Chessboard calibration settings (not in the thesis; OpenCV's stereo_calib sample values).

    ``board`` counts inner corners (columns, rows); ``square_m`` is the square side in metres
    (it only scales T, P2 and Q). A pair whose stereo RMS is above ``max_pair_rms_ratio`` times
    the median pair's (and above ``min_reject_rms_px``) is rejected and the calibration re-run.
    """

    model_config = ConfigDict(extra="forbid")

    board: tuple[int, int] = (9, 6)
    square_m: float = Field(0.025, gt=0.0)
    subpix_window_px: int = Field(11, ge=2, le=50)
    max_pair_rms_ratio: float = Field(3.0, gt=1.0)
    min_reject_rms_px: float = Field(1.0, gt=0.0)
    min_pairs: int = Field(3, ge=1)
    alpha: float = Field(0.0, ge=-1.0, le=1.0)

    @field_validator("board")
    @classmethod
    def _board(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 2:
            raise ValueError(f"board needs at least 2x2 inner corners, got {v}")
        return v


class StereoCalibration(BaseModel):
    """A calibrated, rectifiable stereo pair (OpenCV conventions; lengths in metres).

    ``T`` and ``R`` map left-camera points to right-camera points. ``R1``/``P1`` and
    ``R2``/``P2`` rectify; ``Q`` reprojects (x, y, disparity, 1) of the rectified left image to
    3-D. ``image_size`` is (width, height). ``rectified_input`` marks a camera whose images are
    already rectified (rectification is then a no-op).
    """

    model_config = ConfigDict(extra="forbid")

    image_size: tuple[int, int]
    K1: Matrix
    D1: list[float]
    K2: Matrix
    D2: list[float]
    R: Matrix
    T: list[float]
    R1: Matrix
    R2: Matrix
    P1: Matrix
    P2: Matrix
    Q: Matrix
    rms_px: float | None = None
    rectified_input: bool = False

    @field_validator("image_size")
    @classmethod
    def _size(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 1:
            raise ValueError(f"image_size must be positive (width, height), got {v}")
        return v

    def array(self, name: str) -> NDArray[np.float64]:
        """One of the matrices as a numpy array (e.g. ``calib.array("Q")``)."""
        return np.asarray(getattr(self, name), dtype=np.float64)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    def write(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        with atomic_write(p) as f:
            f.write(self.model_dump_json(indent=2).encode())
        return p

    @staticmethod
    def rectified(
        K: NDArray[np.floating], baseline_m: float, image_size: tuple[int, int]
    ) -> StereoCalibration:
        """The calibration of a camera that outputs rectified images (left intrinsics ``K``,
        right camera ``baseline_m`` to the right of the left one)."""
        k = np.asarray(K, dtype=np.float64)
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0:
            raise StalkbotError(f"K must be a 3x3 intrinsic matrix, got {k.tolist()}")
        if not baseline_m > 0:
            raise StalkbotError(f"baseline must be positive metres, got {baseline_m}")
        fx, cx, cy = k[0, 0], k[0, 2], k[1, 2]
        p1 = np.hstack([k, np.zeros((3, 1))])
        p2 = p1.copy()
        p2[0, 3] = -fx * baseline_m
        q = np.array(
            [[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, fx], [0, 0, 1.0 / baseline_m, 0]],
            dtype=np.float64,
        )
        eye = np.eye(3).tolist()
        return StereoCalibration(
            image_size=(int(image_size[0]), int(image_size[1])),
            K1=k.tolist(), D1=[0.0] * 5, K2=k.tolist(), D2=[0.0] * 5,
            R=eye, T=[-baseline_m, 0.0, 0.0], R1=eye, R2=eye,
            P1=p1.tolist(), P2=p2.tolist(), Q=q.tolist(), rectified_input=True,
        )  # fmt: skip


class PairResult(BaseModel):
    """What happened to one calibration pair."""

    left: str
    right: str
    used: bool
    reason: str = ""
    rms_px: float | None = None


class CalibrationReport(BaseModel):
    calibration: StereoCalibration
    pairs: list[PairResult]

    @property
    def rejected(self) -> list[PairResult]:
        return [p for p in self.pairs if not p.used]


def _read_grey(path: Path) -> NDArray[np.uint8]:
    if not path.is_file():
        raise InputFileError(path, "no such image file")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputFileError(path, "not a readable image (OpenCV could not decode it)")
    return img


def _corners(img: NDArray[np.uint8], params: CalibrationParams) -> NDArray[np.float32] | None:
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(img, params.board, flags=flags)
    if not found:
        return None
    w = params.subpix_window_px
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(img, corners, (w, w), (-1, -1), crit)


def _stereo(
    obj: list[NDArray[np.float32]],
    pl: list[NDArray[np.float32]],
    pr: list[NDArray[np.float32]],
    size: tuple[int, int],
) -> tuple[float, tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    _, k1, d1, _, _ = cv2.calibrateCamera(obj, pl, size, None, None)
    _, k2, d2, _, _ = cv2.calibrateCamera(obj, pr, size, None, None)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    out = cv2.stereoCalibrateExtended(
        obj, pl, pr, k1, d1, k2, d2, size, None, None,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit,
    )  # fmt: skip
    rms, k1, d1, k2, d2, r, t = out[:7]
    per_view = np.asarray(out[-1], dtype=np.float64).reshape(len(obj), -1).mean(axis=1)
    return float(rms), (k1, d1, k2, d2, r, t), per_view


def calibrate_stereo(
    left_paths: Sequence[str | os.PathLike[str]],
    right_paths: Sequence[str | os.PathLike[str]],
    params: CalibrationParams | None = None,
) -> CalibrationReport:
    """Calibrate a stereo pair from chessboard images; pairs are matched by position in the
    two lists (sort them the same way)."""
    params = params or CalibrationParams()
    if len(left_paths) != len(right_paths):
        raise StalkbotError(
            f"got {len(left_paths)} left and {len(right_paths)} right images; "
            "calibration needs them in pairs"
        )
    if not left_paths:
        raise StalkbotError("no calibration images given")
    cols, rows = params.board
    grid = np.zeros((cols * rows, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * params.square_m
    size: tuple[int, int] | None = None
    pairs: list[PairResult] = []
    found: list[tuple[int, NDArray[np.float32], NDArray[np.float32]]] = []
    for lp, rp in zip(left_paths, right_paths, strict=True):
        lpath, rpath = Path(lp), Path(rp)
        li, ri = _read_grey(lpath), _read_grey(rpath)
        for path, img in ((lpath, li), (rpath, ri)):
            s = (img.shape[1], img.shape[0])
            if size is None:
                size = s
            elif s != size:
                raise InputFileError(
                    path, f"is {s[0]}x{s[1]} but the first image is {size[0]}x{size[1]}"
                )
        pr = PairResult(left=str(lpath), right=str(rpath), used=False)
        cl, cr = _corners(li, params), _corners(ri, params)
        if cl is None or cr is None:
            which = "both" if cl is None and cr is None else "left" if cl is None else "right"
            pr.reason = f"{cols}x{rows} board not found in the {which} image(s)"
        else:
            found.append((len(pairs), cl, cr))
        pairs.append(pr)
    assert size is not None
    if len(found) < params.min_pairs:
        raise StalkbotError(
            f"the {cols}x{rows} board was found in both views of only {len(found)} of "
            f"{len(pairs)} pairs; need at least {params.min_pairs} (check --board: inner corners)"
        )
    obj = [grid] * len(found)
    rms, mats, per_view = _stereo(obj, [f[1] for f in found], [f[2] for f in found], size)
    limit = max(params.min_reject_rms_px, params.max_pair_rms_ratio * float(np.median(per_view)))
    bad = per_view > limit
    if bad.any() and (~bad).sum() >= params.min_pairs:
        for (i, _, _), e in zip(found, per_view, strict=True):
            if e > limit:
                pairs[i].reason = f"reprojection error {e:.2f} px above {limit:.2f} px"
        found = [f for f, b in zip(found, bad, strict=True) if not b]
        obj = [grid] * len(found)
        rms, mats, per_view = _stereo(obj, [f[1] for f in found], [f[2] for f in found], size)
    for (i, _, _), e in zip(found, per_view, strict=True):
        pairs[i].used, pairs[i].rms_px = True, float(e)
    k1, d1, k2, d2, r, t = mats
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        k1, d1, k2, d2, size, r, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=params.alpha
    )
    calib = StereoCalibration(
        image_size=size,
        K1=k1.tolist(), D1=d1.ravel().tolist(), K2=k2.tolist(), D2=d2.ravel().tolist(),
        R=r.tolist(), T=t.ravel().tolist(), R1=r1.tolist(), R2=r2.tolist(),
        P1=p1.tolist(), P2=p2.tolist(), Q=q.tolist(), rms_px=rms,
    )  # fmt: skip
    return CalibrationReport(calibration=calib, pairs=pairs)


def rectify_pair(
    left: NDArray[np.generic], right: NDArray[np.generic], calib: StereoCalibration
) -> tuple[NDArray[np.generic], NDArray[np.generic]]:
    """Undistort and rectify a raw pair with ``calib``; sizes must match the calibration."""
    check_image_size(left, calib, "left")
    check_image_size(right, calib, "right")
    if calib.rectified_input:
        return left, right
    size = calib.image_size
    out = []
    for img, k, d, r, p in ((left, "K1", "D1", "R1", "P1"), (right, "K2", "D2", "R2", "P2")):
        mx, my = cv2.initUndistortRectifyMap(
            calib.array(k), calib.array(d), calib.array(r), calib.array(p), size, cv2.CV_32FC1
        )
        out.append(cv2.remap(np.asarray(img), mx, my, cv2.INTER_LINEAR))
    return out[0], out[1]


def check_image_size(image: NDArray[np.generic], calib: StereoCalibration, name: str) -> None:
    """Raise a clear error if ``image`` is not the size the calibration was made for."""
    h, w = np.asarray(image).shape[:2]
    if (w, h) != tuple(calib.image_size):
        cw, ch = calib.image_size
        raise StalkbotError(
            f"the {name} image is {w}x{h} but the calibration is for {cw}x{ch} images; "
            "use the calibration made with this camera and resolution"
        )


def _from_dict(data: Any, path: Path) -> StereoCalibration:
    if isinstance(data, dict) and "calibration" in data and "K1" not in data:
        data = data["calibration"]
    if not isinstance(data, dict):
        raise InputFileError(path, "not a calibration: expected a JSON object")
    if "K1" in data:
        try:
            return StereoCalibration.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(x) for x in first["loc"])
            raise InputFileError(path, f"bad calibration field {loc}: {first['msg']}") from exc
    if "K" in data:
        baseline = data.get("baseline_m", data.get("baseline"))
        size = data.get("image_size")
        if size is None and "width" in data and "height" in data:
            size = (data["width"], data["height"])
        if baseline is None or size is None:
            raise InputFileError(
                path, "a rectified-camera calibration needs K, baseline_m and image_size"
            )
        try:
            calib = StereoCalibration.rectified(
                np.asarray(data["K"], dtype=np.float64), float(baseline), tuple(size)
            )
            if "Q" in data:  # the camera's own reprojection matrix wins over ours
                q = np.asarray(data["Q"], dtype=np.float64)
                if q.shape != (4, 4) or not np.isfinite(q).all():
                    raise ValueError(f"Q must be a finite 4x4 matrix, got shape {q.shape}")
                calib = calib.model_copy(update={"Q": q.tolist()})
            return calib
        except (TypeError, ValueError) as exc:
            raise InputFileError(path, f"bad rectified-camera calibration ({exc})") from exc
        except StalkbotError as exc:
            raise InputFileError(path, str(exc)) from exc
    raise InputFileError(
        path, "not a calibration: expected stalkbot calibrate output (K1, ..., Q) or K + baseline_m"
    )


def load_calibration(path: str | os.PathLike[str]) -> StereoCalibration:
    """Read a calibration JSON: ``stalkbot calibrate`` output, or a rectified camera's
    ``K``/``baseline_m``/``image_size`` (top level or under ``"calibration"``, as in a twin
    ``manifest.json``)."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(p, "no such calibration file")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputFileError(p, f"not valid JSON ({exc})") from exc
    return _from_dict(data, p)
