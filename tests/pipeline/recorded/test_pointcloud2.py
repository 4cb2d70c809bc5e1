"""PointCloud2 decoding: layouts as drivers write them (offsets with padding, other datatypes,
big-endian, organised rows with padding, packed colour, PCL's repeated padding fields), and the
messages that are refused or warned about. Messages are built as rosbags' own message objects
(:class:`pipeline.recorded.writer.BagWriter`), so the layout is rosbags' PointField's."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

from pipeline.cloud import NonFinitePointsWarning
from pipeline.errors import StalkbotError
from pipeline.recorded.pointcloud2 import decode_pointcloud2
from pipeline.recorded.writer import BagWriter

W = BagWriter("unused.bag", "ros1")  # only builds messages: nothing is opened or written
STAMP = 1_700_000_000_123_456_789


def layout(names: list[str], formats: list[str], offsets: list[int], itemsize: int) -> np.dtype:
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})


def test_offsets_with_padding_as_the_luminar_lays_them_out() -> None:
    rng = np.random.default_rng(0)
    dt = layout(["x", "y", "z", "intensity", "time_sec", "laser_id"],
                ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"], [0, 4, 8, 16, 20, 28], 32)  # fmt: skip
    pts = np.zeros(500, dt)
    for k in "xyz":
        pts[k] = rng.uniform(-50, 50, 500)
    pts["intensity"] = rng.uniform(0, 1, 500)
    pts["time_sec"] = 1583971570
    pts["laser_id"] = rng.integers(0, 16, 500)
    msg = W.pointcloud2(pts, STAMP, "lidar")
    assert msg.point_step == 32 and [f.offset for f in msg.fields] == [0, 4, 8, 16, 20, 28]
    d = decode_pointcloud2(msg, "topic /p message 0")
    raw = bytes(msg.data)
    for i in (0, 17, 499):  # an independent decode of the bytes
        x, y, z = struct.unpack_from("<3f", raw, 32 * i)
        assert tuple(d.cloud.xyz[i]) == (x, y, z)
        assert d.fields["intensity"][i] == struct.unpack_from("<f", raw, 32 * i + 16)[0]
        assert d.fields["laser_id"][i] == struct.unpack_from("<H", raw, 32 * i + 28)[0]
    assert d.cloud.xyz.dtype == np.float64 and d.cloud.rgb is None
    assert set(d.fields) == {"intensity", "time_sec", "laser_id"}
    assert d.fields["time_sec"].dtype == np.uint32 and (d.fields["time_sec"] == 1583971570).all()


def test_float64_int16_uint8_and_a_counted_field() -> None:
    names = ["x", "y", "z", "ring", "flags", "normal"]
    formats = ["<f8", "<f8", "<f8", "<i2", "u1", ("<f4", (3,))]
    dt = layout(names, formats, [0, 8, 16, 24, 26, 28], 40)
    pts = np.zeros(4, dt)
    pts["x"] = [1e6 + 0.125, -2.5, 3.0, 0.1]  # a float64 coordinate float32 could not hold
    pts["y"], pts["z"] = [1, 2, 3, 4], [-1, -2, -3, -4]
    pts["ring"] = [-7, 0, 31000, -32000]
    pts["flags"] = [0, 1, 255, 128]
    pts["normal"] = [[0, 0, 1], [0, 1, 0], [1, 0, 0], [0.6, 0.8, 0]]
    d = decode_pointcloud2(W.pointcloud2(pts, STAMP, "f"), "m")
    assert d.cloud.xyz[0, 0] == 1e6 + 0.125
    np.testing.assert_array_equal(d.cloud.xyz[:, 2], [-1, -2, -3, -4])
    assert (
        d.fields["ring"].tolist() == [-7, 0, 31000, -32000] and d.fields["ring"].dtype == np.int16
    )
    assert d.fields["flags"].tolist() == [0, 1, 255, 128]
    assert d.fields["normal"].shape == (4, 3)
    np.testing.assert_allclose(d.fields["normal"][3], [0.6, 0.8, 0], rtol=1e-6)


def test_big_endian_clouds_decode_to_the_same_values() -> None:
    rng = np.random.default_rng(1)
    big = layout(["x", "y", "z", "intensity"], [">f4", ">f4", ">f4", ">u2"], [0, 4, 8, 12], 16)
    pts = np.zeros(100, big)
    for k in "xyz":
        pts[k] = rng.normal(0, 10, 100)
    pts["intensity"] = rng.integers(0, 65535, 100)
    msg = W.pointcloud2(pts, STAMP, "f")
    assert msg.is_bigendian
    d = decode_pointcloud2(msg, "m")
    x0 = struct.unpack_from(">f", bytes(msg.data), 0)[0]
    assert d.cloud.xyz[0, 0] == x0
    np.testing.assert_array_equal(d.cloud.xyz[:, 1], pts["y"].astype(np.float64))
    np.testing.assert_array_equal(d.fields["intensity"], pts["intensity"])
    assert d.fields["intensity"].dtype.byteorder in ("=", "<", "|")


def test_organised_cloud_with_row_padding_keeps_row_major_order() -> None:
    dt = layout(["x", "y", "z"], ["<f4"] * 3, [0, 4, 8], 16)
    h, w = 3, 5
    pts = np.zeros((h, w), dt)
    pts["x"] = np.arange(w)[None, :]
    pts["y"] = np.arange(h)[:, None]
    pts["z"] = 1.0
    pts["z"][1, 2] = np.nan  # a hole of the organised cloud
    msg = W.pointcloud2(pts, STAMP, "cam_optical_frame", row_pad=7)
    assert msg.row_step == w * 16 + 7 and msg.height == h
    with pytest.warns(NonFinitePointsWarning, match=r"topic /c message 4: dropped 1 of 15"):
        d = decode_pointcloud2(msg, "topic /c message 4")
    assert (d.height, d.width, d.dropped) == (h, w, 1)
    expect = [(x, y) for y in range(h) for x in range(w) if (x, y) != (2, 1)]
    assert [tuple(p) for p in d.cloud.xyz[:, :2].astype(int)] == expect


def test_packed_rgb_and_repeated_padding_fields() -> None:
    dt = layout(["x", "y", "z", "_", "rgb"], ["<f4", "<f4", "<f4", "<f4", "<f4"],
                [0, 4, 8, 12, 16], 32)  # fmt: skip
    pts = np.zeros(3, dt)
    packed = np.array([0x00FF8000, 0x000000FF, 0x00123456], dtype=np.uint32)
    pts["rgb"] = packed.view(np.float32)  # PCL packs 0x00RRGGBB into a float32's bits
    msg = W.pointcloud2(pts, STAMP, "f")
    pad = type(msg.fields[0])(name="_", offset=20, datatype=7, count=1)
    msg.fields.append(pad)  # PCL names every padding field "_"
    d = decode_pointcloud2(msg, "m")
    assert d.cloud.rgb is not None
    assert d.cloud.rgb.tolist() == [[255, 128, 0], [0, 0, 255], [0x12, 0x34, 0x56]]
    assert "rgb" not in d.fields and set(d.fields) == {"_"}


def test_a_cloud_without_xyz_is_refused_with_the_message_named() -> None:
    dt = layout(["range", "intensity"], ["<f4", "<f4"], [0, 4], 8)
    with pytest.raises(StalkbotError, match=r"topic /scan message 2: the cloud has no x/y/z field "
                       r"\(its fields: range, intensity\)"):  # fmt: skip
        decode_pointcloud2(W.pointcloud2(np.zeros(3, dt), STAMP, "f"), "topic /scan message 2")


def test_malformed_layouts_are_refused() -> None:
    dt = layout(["x", "y", "z"], ["<f4"] * 3, [0, 4, 8], 12)
    msg = W.pointcloud2(np.zeros(10, dt), STAMP, "f")
    short = W.pointcloud2(np.zeros(10, dt), STAMP, "f")
    short.data = short.data[:-5]
    with pytest.raises(StalkbotError, match=r"m: the data has 115 bytes.*need 120"):
        decode_pointcloud2(short, "m")
    msg.fields[2].offset = 10  # z would run past the 12-byte point
    with pytest.raises(StalkbotError, match="does not fit in a point of point_step 12"):
        decode_pointcloud2(msg, "m")
    msg.fields[2].offset, msg.fields[2].datatype = 8, 9
    with pytest.raises(StalkbotError, match="datatype 9"):
        decode_pointcloud2(msg, "m")


def test_nan_points_are_dropped_with_a_warning_and_fields_stay_aligned() -> None:
    dt = layout(["x", "y", "z", "i"], ["<f4"] * 4, [0, 4, 8, 12], 16)
    pts = np.zeros(6, dt)
    pts["x"] = [0, np.nan, 2, np.inf, 4, 5]
    pts["i"] = [10, 11, 12, 13, 14, 15]
    with pytest.warns(NonFinitePointsWarning, match="dropped 2 of 6 points"):
        d = decode_pointcloud2(W.pointcloud2(pts, STAMP, "f"), "m")
    assert d.cloud.xyz[:, 0].tolist() == [0, 2, 4, 5] and d.fields["i"].tolist() == [10, 12, 14, 15]
    pts["x"] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # all gone: no warning here, the caller says what it means
        d = decode_pointcloud2(W.pointcloud2(pts, STAMP, "f"), "m")
    assert len(d.cloud) == 0 and d.dropped == 6
