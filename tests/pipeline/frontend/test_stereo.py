"""Stereo matching: synthetic pairs with known disparity, the real Middlebury Aloe pair with its
ground truth, reprojection with Q, and bad input."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputFileError, StalkbotError
from pipeline.frontend.calibration import StereoCalibration
from pipeline.frontend.params import BmParams, SgbmParams
from pipeline.frontend.stereo import compute_disparity, disparity_to_cloud, read_image


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 1.2)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def _pair(d_near: int, d_far: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A far textured plane with a near textured square in front; returns left, right, truth."""
    h, w = 240, 320
    far = _texture(h, w + 200, 1)
    near = _texture(h, w + 200, 2)
    truth = np.full((h, w), float(d_far))
    truth[60:180, 120:240] = d_near
    left = far[:, 100 : 100 + w].copy()
    left[60:180, 120:240] = near[60:180, 220:340]
    # Right image: a point at left column x is seen at x - d.
    right = far[:, 100 + d_far : 100 + d_far + w].copy()
    right[60:180, 120 - d_near : 240 - d_near] = near[60:180, 220:340]
    return left, right, truth


def test_sgbm_recovers_two_planes() -> None:
    left, right, truth = _pair(40, 12)
    disp = compute_disparity(left, right, SgbmParams(num_disparities=64))
    assert disp.dtype == np.float32 and disp.shape == truth.shape
    valid = np.isfinite(disp)
    assert valid.mean() > 0.8
    err = np.abs(disp[valid] - truth[valid])
    assert np.median(err) < 0.3
    assert (err > 2).mean() < 0.02


def test_downsampled_disparity_is_in_full_resolution_pixels() -> None:
    left, right, truth = _pair(40, 12)
    disp = compute_disparity(left, right, SgbmParams(num_disparities=64, downsample=2))
    assert disp.shape == truth.shape
    valid = np.isfinite(disp)
    assert valid.mean() > 0.7
    assert np.median(np.abs(disp[valid] - truth[valid])) < 1.0


def test_bm_on_grey_pair() -> None:
    left, right, truth = _pair(30, 10)
    gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    disp = compute_disparity(gl, gr, BmParams(num_disparities=48, block_size=11))
    valid = np.isfinite(disp)
    assert valid.mean() > 0.6
    assert np.median(np.abs(disp[valid] - truth[valid])) < 0.5


def _bad_share(disp: np.ndarray, truth: np.ndarray) -> float:
    """Share of valid pixels more than 2 px off the truth."""
    v = np.isfinite(disp)
    return float((np.abs(disp[v] - truth[v]) > 2).mean())


def test_lr_check_removes_occlusion_errors() -> None:
    left, right, truth = _pair(40, 12)
    plain = compute_disparity(left, right, SgbmParams(num_disparities=64))
    checked = compute_disparity(left, right, SgbmParams(num_disparities=64, lr_check=True))
    assert np.isfinite(checked).sum() < np.isfinite(plain).sum()
    assert _bad_share(checked, truth) <= _bad_share(plain, truth)


@pytest.mark.parametrize(
    "params",
    [SgbmParams(), SgbmParams(lr_check=True), SgbmParams(downsample=2, lr_check=True)],
    ids=["default", "lr-check", "downsample-2"],
)
def test_aloe_quality(shared_data: Path, params: SgbmParams) -> None:
    aloe = shared_data / "stereo_aloe"
    left, right = read_image(aloe / "aloeL.jpg"), read_image(aloe / "aloeR.jpg")
    gt = cv2.imread(str(aloe / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    disp = compute_disparity(left, right, params)
    known = gt > 0
    valid = known & np.isfinite(disp)
    coverage = valid.sum() / known.sum()
    err = np.abs(disp[valid] - gt[valid])
    # Target 75 % / 5 %; measured 85.4 / 2.4 %, 83.1 / 1.5 %, 82.7 / 2.8 %.
    assert coverage >= 0.75
    assert (err > 2).mean() <= 0.05
    assert np.median(err) < 0.5


def test_disparity_to_cloud_depth_and_colour() -> None:
    k = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    calib = StereoCalibration.rectified(k, 0.1, (320, 240))
    disp = np.full((240, 320), np.nan, dtype=np.float32)
    disp[100, 200] = 25.0  # z = f B / d = 2 m
    disp[10, 10] = 50.0  # 1 m
    disp[20, 20] = -3.0  # invalid
    img = np.zeros((240, 320, 3), np.uint8)
    img[100, 200] = (10, 20, 30)
    cloud = disparity_to_cloud(disp, img, calib.array("Q"))
    assert len(cloud) == 2
    row = int(np.argmax(cloud.xyz[:, 2]))
    np.testing.assert_allclose(cloud.xyz[row], [(200 - 160) * 2 / 500, (100 - 120) * 2 / 500, 2.0])
    np.testing.assert_array_equal(cloud.rgb[row], (10, 20, 30))
    near = disparity_to_cloud(disp, img[:, :, 0], calib.array("Q"), max_depth_m=1.5)
    assert len(near) == 1 and near.rgb is not None and near.rgb.shape == (1, 3)


def test_empty_disparity_gives_empty_cloud() -> None:
    disp = np.full((10, 10), np.nan, dtype=np.float32)
    cloud = disparity_to_cloud(disp, np.zeros((10, 10), np.uint8), np.eye(4))
    assert len(cloud) == 0


def test_bad_input() -> None:
    a, b = _texture(100, 120), _texture(100, 130)
    with pytest.raises(StalkbotError, match="differ in size"):
        compute_disparity(a, b, SgbmParams(num_disparities=16))
    with pytest.raises(StalkbotError, match="disparity map is"):
        disparity_to_cloud(np.zeros((5, 5)), a, np.eye(4))
    with pytest.raises(StalkbotError, match="4x4"):
        disparity_to_cloud(np.zeros((100, 120)), a, np.eye(3))
    with pytest.raises(ValueError, match="odd"):
        SgbmParams(block_size=4)


def test_read_image_errors(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="no such"):
        read_image(tmp_path / "missing.png")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(InputFileError, match="not a readable image"):
        read_image(junk)


def test_params_round_trip() -> None:
    for p in (SgbmParams(downsample=4), BmParams()):
        assert type(p).model_validate_json(p.model_dump_json()) == p


def test_fill_bridges_small_gaps_inside_surfaces_only() -> None:
    from pipeline.frontend.stereo import _fill_rows

    row = np.array([[10, np.nan, np.nan, 11, np.nan, 30, np.nan, np.nan, np.nan, np.nan, 30.5]],
                   dtype=np.float32)  # fmt: skip
    out = _fill_rows(row, max_px=3, max_jump=1.0)
    np.testing.assert_allclose(out[0, 1:3], [10 + 1 / 3, 10 + 2 / 3], rtol=1e-6)
    assert np.isnan(out[0, 4])  # 11 -> 30 is a depth jump
    assert np.isnan(out[0, 6:10]).all()  # a 4-pixel gap is wider than max_px
