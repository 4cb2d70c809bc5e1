"""Stereo calibration on OpenCV's real chessboard pairs, rectification, and the file format."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputFileError, StalkbotError
from pipeline.frontend.calibration import (
    CalibrationParams,
    calibrate_stereo,
    load_calibration,
    rectify_pair,
)


@pytest.fixture(scope="module")
def pairs(shared_data: Path) -> tuple[list[Path], list[Path]]:
    folder = shared_data / "stereo_aloe" / "calib_pairs"
    return sorted(folder.glob("left*.jpg")), sorted(folder.glob("right*.jpg"))


@pytest.fixture(scope="module")
def report(pairs: tuple[list[Path], list[Path]]):
    return calibrate_stereo(*pairs, CalibrationParams(board=(9, 6), square_m=1.0))


def test_real_pairs_calibrate_below_one_pixel(report) -> None:
    calib = report.calibration
    assert calib.rms_px is not None and calib.rms_px < 1.0
    assert calib.image_size == (640, 480)
    assert len(report.pairs) == 13
    assert len(report.pairs) - len(report.rejected) >= 10
    assert all(p.reason for p in report.rejected)
    # The right camera sits along -x of the left one (OpenCV convention: T = left -> right).
    assert calib.T[0] < 0 and abs(calib.T[0]) > 5 * max(abs(calib.T[1]), abs(calib.T[2]))


def test_rectified_corners_share_rows(report, pairs) -> None:
    calib = report.calibration
    errors = []
    for lp, rp in zip(*pairs, strict=True):
        left, right = cv2.imread(str(lp), 0), cv2.imread(str(rp), 0)
        rl, rr = rectify_pair(left, right, calib)
        ok_l, cl = cv2.findChessboardCorners(rl, (9, 6))
        ok_r, cr = cv2.findChessboardCorners(rr, (9, 6))
        if ok_l and ok_r:
            errors.append(np.abs(cl.reshape(-1, 2)[:, 1] - cr.reshape(-1, 2)[:, 1]).mean())
    assert len(errors) >= 8
    assert float(np.median(errors)) < 0.5  # measured about 0.27 px


def test_json_round_trip(report, tmp_path: Path) -> None:
    calib = report.calibration
    path = calib.write(tmp_path / "calib.json")
    back = load_calibration(path)
    assert back == calib
    np.testing.assert_allclose(back.array("Q"), calib.array("Q"))


def test_rectified_camera_form_loads(tmp_path: Path) -> None:
    k = [[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]]
    top = tmp_path / "cam.json"
    top.write_text(json.dumps({"K": k, "baseline_m": 0.07, "image_size": [1280, 720]}))
    nested = tmp_path / "manifest.json"
    nested.write_text(
        json.dumps(
            {
                "frames": [],
                "calibration": {"K": k, "baseline_m": 0.07, "width": 1280, "height": 720},
            }
        )
    )
    for path in (top, nested):
        calib = load_calibration(path)
        assert calib.rectified_input and calib.image_size == (1280, 720)
        q = calib.array("Q")
        point = q @ np.array([640.0, 360.0, 70.0, 1.0])  # d = f B / z -> z = 1 m
        np.testing.assert_allclose(point[:3] / point[3], [0, 0, 1.0])
        img = np.zeros((720, 1280), np.uint8)
        a, b = rectify_pair(img, img, calib)
        assert a is img and b is img


def test_size_mismatch_is_refused(report) -> None:
    img = np.zeros((100, 100), np.uint8)
    with pytest.raises(StalkbotError, match="calibration is for 640x480"):
        rectify_pair(img, img, report.calibration)


def test_bad_files(tmp_path: Path, pairs) -> None:
    with pytest.raises(InputFileError, match="no such"):
        load_calibration(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputFileError, match="not valid JSON"):
        load_calibration(bad)
    bad.write_text(json.dumps({"hello": 1}))
    with pytest.raises(InputFileError, match="not a calibration"):
        load_calibration(bad)
    bad.write_text(json.dumps({"K1": [[1]]}))
    with pytest.raises(InputFileError, match="bad calibration field"):
        load_calibration(bad)
    lefts, rights = pairs
    with pytest.raises(StalkbotError, match="in pairs"):
        calibrate_stereo(lefts[:3], rights[:2])
    with pytest.raises(StalkbotError, match="board was found"):
        calibrate_stereo(lefts[:3], rights[:3], CalibrationParams(board=(7, 7)))
