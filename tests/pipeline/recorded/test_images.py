"""Images and camera models of recordings: raw encodings (padding, 16 bits, Bayer), compressed
images, and a stereo rig's Q against OpenCV's own stereoRectify."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.errors import StalkbotError
from pipeline.recorded.images import (
    camera_model,
    decode_compressed,
    decode_image,
    stereo_rig,
    to_uint8_pair,
)
from pipeline.recorded.writer import BagWriter

W = BagWriter("unused", "ros2-sqlite3")  # builds messages only


def test_raw_encodings_with_padding_and_byte_order() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)
    assert np.array_equal(decode_image(W.image(rgb, "rgb8", 1, "c", pad=3), "m"), rgb)
    bgra = np.dstack([rgb[..., ::-1], np.full((6, 7), 255, np.uint8)])
    assert np.array_equal(decode_image(W.image(bgra, "bgra8", 1, "c"), "m"), rgb)
    deep = rng.integers(0, 4096, (6, 7)).astype(">u2")  # big-endian 12-bit in mono16
    msg = W.image(deep, "mono16", 1, "c", pad=2)
    assert msg.is_bigendian and msg.step == 16
    out = decode_image(msg, "m")
    assert out.dtype == np.uint16 and np.array_equal(out, deep.astype(np.uint16))
    left, right = to_uint8_pair(out, out // 2)
    assert left.dtype == np.uint8 and left.max() == 255 and right.max() == 127


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_mosaics_demosaic_to_their_colour(pattern: str) -> None:
    colour = {"r": 200, "g": 120, "b": 40}
    tile = np.array([[colour[pattern[0]], colour[pattern[1]]],
                     [colour[pattern[2]], colour[pattern[3]]]], np.uint8)  # fmt: skip
    mosaic = np.tile(tile, (8, 8))
    out = decode_image(W.image(mosaic, f"bayer_{pattern}8", 1, "c"), "m")
    assert out.shape == (16, 16, 3)
    assert out[4:12, 4:12].reshape(-1, 3).mean(axis=0) == pytest.approx([200, 120, 40], abs=1)


def test_bad_images_name_the_message() -> None:
    with pytest.raises(StalkbotError, match="topic /c message 3: image encoding 'yuv422'"):
        decode_image(W.image(np.zeros((4, 4, 2), np.uint8), "yuv422", 1, "c"), "topic /c message 3")
    short = W.image(np.zeros((4, 4), np.uint8), "mono8", 1, "c")
    short.data = short.data[:10]
    with pytest.raises(StalkbotError, match="the data has 10 bytes"):
        decode_image(short, "m")
    with pytest.raises(StalkbotError, match="m: OpenCV could not decode the jpeg image"):
        decode_compressed(W.compressed_image(b"\xff\xd8 not really", "jpeg", 1, "c"), "m")


def test_a_calibrated_rig_rectifies_and_reprojects_as_opencv_does() -> None:
    size = (320, 240)
    K1 = np.array([[300.0, 0, 158], [0, 301, 121], [0, 0, 1]])
    K2 = np.array([[302.0, 0, 162], [0, 300, 118], [0, 0, 1]])
    D1, D2 = np.array([-0.1, 0.02, 0.001, 0, 0]), np.array([-0.08, 0.01, 0, 0.001, 0])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    T = np.array([[-0.12], [0.002], [0.001]])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        K1, D1, K2, D2, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    left = camera_model(W.camera_info(size, K1, P1, 1, "l", D1, R1), "l")
    right = camera_model(W.camera_info(size, K2, P2, 1, "r", D2, R2), "r")
    rig = stereo_rig(left, right, rectify=None, where="pair")
    np.testing.assert_allclose(rig.Q, Q, rtol=1e-9, atol=1e-9)
    assert rig.baseline_m == pytest.approx(np.linalg.norm(T), rel=1e-6)
    assert rig.maps is not None
    img = np.random.default_rng(0).integers(0, 256, (240, 320), dtype=np.uint8)
    mx, my = cv2.initUndistortRectifyMap(K1, D1, R1, P1, size, cv2.CV_32FC1)
    assert np.array_equal(rig.rectify(img, img)[0], cv2.remap(img, mx, my, cv2.INTER_LINEAR))
    with pytest.raises(StalkbotError, match=r"right camera.s P\[0,3\] is 0, not negative"):
        stereo_rig(right, left, rectify=None, where="pair")
