"""sensor_msgs/PointCloud2 decoded into a :class:`~pipeline.cloud.PointCloud`, vectorised.

A PointCloud2 is ``height`` rows of ``width`` points, each ``point_step`` bytes, rows
``row_step`` bytes apart (an organised cloud may pad its rows); its ``fields`` say where each
value lies in a point (name, byte offset, datatype 1..8 = int8, uint8, int16, uint16, int32,
uint32, float32, float64, and a count), in the byte order ``is_bigendian`` gives. The payload is
viewed in place as a numpy structured array built from exactly that layout (offsets, padding,
item size), so no point is touched by Python, and any layout a driver writes is read as it is.

What comes out: ``xyz`` as float64 metres; colour from a packed ``rgb`` / ``rgba`` field (PCL's
float32 or uint32 holding 0x00RRGGBB) or from separate ``r``, ``g``, ``b`` fields, else none;
every other field as an array per point (``intensity``, ``ring``, ``time``...). Points with a
NaN or infinite coordinate (a lidar's misses, holes of an organised cloud) are dropped with a
:class:`~pipeline.cloud.NonFinitePointsWarning` that names the message and the count. A cloud
without x, y and z, an unknown datatype, a field outside the point, or a payload shorter than
its header promises is an error naming the message.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import NonFinitePointsWarning, PointCloud
from pipeline.errors import StalkbotError

DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatype codes -> numpy type codes (without byte order)."""

PACKED_COLOUR = ("rgb", "rgba")
SPLIT_COLOUR = ("r", "g", "b")


@dataclass(frozen=True)
class DecodedCloud:
    """A decoded PointCloud2: the cloud (finite points only), the other fields per kept point,
    how many points were dropped as non-finite, and the message's row layout."""

    cloud: PointCloud
    fields: dict[str, NDArray[Any]] = field(default_factory=dict)
    dropped: int = 0
    height: int = 1
    width: int = 0


def point_dtype(
    fields: list[Any], point_step: int, bigendian: bool, where: str
) -> tuple[np.dtype[Any], list[str]]:
    """The structured dtype of one point (item size ``point_step``) and its field names.

    A field named like an earlier one is skipped (PCL names padding fields ``_``, possibly
    several times); packed colour is read as uint32, the bits it holds."""
    order = ">" if bigendian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    for f in fields:
        name, offset, datatype = str(f.name), int(f.offset), int(f.datatype)
        count = max(1, int(f.count))
        if not name or name in names:
            continue
        if datatype not in DATATYPES:
            raise StalkbotError(
                f"{where}: field {name!r} has datatype {datatype}, which is not a "
                "sensor_msgs/PointField type (1..8)"
            )
        code = DATATYPES[datatype]
        if name in PACKED_COLOUR and np.dtype(code).itemsize == 4 and count == 1:
            code = "u4"
        base = np.dtype(order + code)
        size = base.itemsize * count
        if offset < 0 or offset + size > point_step:
            raise StalkbotError(
                f"{where}: field {name!r} ({size} bytes at offset {offset}) does not fit in "
                f"a point of point_step {point_step} bytes"
            )
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    return dtype, names


def _points(msg: Any, dtype: np.dtype[Any], where: str) -> NDArray[np.void]:
    """The payload as a (height, width) structured array, viewed in place (rows honour
    ``row_step`` padding)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data = msg.data
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    if height == 1 and row_step < width * point_step:
        row_step = width * point_step  # unorganised clouds often leave row_step unset
    if row_step < width * point_step:
        raise StalkbotError(
            f"{where}: row_step {row_step} is less than width {width} x point_step {point_step}"
        )
    need = (height - 1) * row_step + width * point_step if height and width else 0
    if buf.nbytes < need:
        raise StalkbotError(
            f"{where}: the data has {buf.nbytes} bytes, but {height} rows of {width} points "
            f"({point_step} bytes each, rows {row_step} bytes apart) need {need}"
        )
    if row_step == width * point_step:
        return np.frombuffer(buf, dtype=dtype, count=height * width).reshape(height, width)
    return np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))


def _column(points: NDArray[np.void], name: str) -> NDArray[Any]:
    """One field for every point, native byte order, flattened (a count > 1 field keeps its
    last axis)."""
    values = points[name]
    flat = values.reshape((-1, *values.shape[2:]))
    return flat.astype(flat.dtype.newbyteorder("="), copy=False)


def _colour(points: NDArray[np.void], names: list[str]) -> NDArray[np.uint8] | None:
    packed = next((n for n in PACKED_COLOUR if n in names), None)
    if packed is not None and points.dtype[packed].kind == "u":
        bits = _column(points, packed).astype(np.uint32, copy=False)
        rgb = np.empty((bits.shape[0], 3), dtype=np.uint8)
        rgb[:, 0] = (bits >> 16) & 0xFF
        rgb[:, 1] = (bits >> 8) & 0xFF
        rgb[:, 2] = bits & 0xFF
        return rgb
    if all(n in names for n in SPLIT_COLOUR):
        cols = [_column(points, n) for n in SPLIT_COLOUR]
        if all(c.ndim == 1 for c in cols):
            stacked = np.column_stack(cols)
            if stacked.dtype.kind == "f" and stacked.size and np.nanmax(stacked) <= 1.0:
                stacked = stacked * 255.0
            return np.clip(np.nan_to_num(stacked), 0, 255).astype(np.uint8)
    return None


def decode_pointcloud2(msg: Any, where: str = "PointCloud2") -> DecodedCloud:
    """Decode a sensor_msgs/PointCloud2 (see the module doc); ``where`` names the message in
    errors and warnings (e.g. ``topic /points message 3``). A cloud with no finite point is
    returned empty (``dropped`` says how many there were); the caller decides what an empty
    frame means."""
    point_step = int(msg.point_step)
    dtype, names = point_dtype(list(msg.fields), point_step, bool(msg.is_bigendian), where)
    missing = [a for a in ("x", "y", "z") if a not in names]
    if missing:
        have = ", ".join(names) or "none"
        raise StalkbotError(
            f"{where}: the cloud has no {'/'.join(missing)} field (its fields: {have}), so it "
            "has no point coordinates"
        )
    if point_step <= 0 and int(msg.width) * int(msg.height) > 0:
        raise StalkbotError(f"{where}: point_step is {point_step}")
    points = _points(msg, dtype, where)
    n = points.size
    xyz = np.empty((n, 3), dtype=np.float64)
    for k, axis in enumerate(("x", "y", "z")):
        col = points[axis].reshape(n, -1)[:, 0] if n else np.empty(0)
        xyz[:, k] = col
    rgb = _colour(points, names)
    others = {
        name: _column(points, name)
        for name in names
        if name not in ("x", "y", "z")
        and not (rgb is not None and name in (*PACKED_COLOUR, *SPLIT_COLOUR))
    }
    finite = np.isfinite(xyz).all(axis=1)
    dropped = int(n - np.count_nonzero(finite))
    if dropped:
        if dropped < n:
            warnings.warn(
                f"{where}: dropped {dropped} of {n} points with NaN or infinite coordinates",
                NonFinitePointsWarning,
                stacklevel=2,
            )
        xyz = xyz[finite]
        rgb = None if rgb is None else rgb[finite]
        others = {k: v[finite] for k, v in others.items()}
    return DecodedCloud(PointCloud(xyz, rgb), others, dropped, int(msg.height), int(msg.width))
