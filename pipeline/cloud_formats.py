"""PLY, PCD and NPZ parsing and writing behind :func:`pipeline.cloud.read_cloud` and
:func:`pipeline.cloud.write_cloud`.

They work on a cloud's arrays (:class:`CloudArrays`), not on :class:`pipeline.cloud.PointCloud`,
so the cloud module imports this one and never the other way round. Parsers raise
:class:`pipeline.errors.InputFileError` naming the file and the problem; writers write to an
open binary file (the caller makes the write atomic).
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, NamedTuple

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputFileError
from pipeline.o3d import open3d

if TYPE_CHECKING:
    import open3d as o3d

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


class CloudArrays(NamedTuple):
    """A cloud's row-aligned arrays as a file holds them: ``xyz`` (N, 3), ``rgb`` (N, 3) of any
    numeric type or None, ``normals`` (N, 3) or None; :class:`pipeline.cloud.PointCloud`
    checks their shapes and converts their types."""

    xyz: NDArray[np.float64]
    rgb: NDArray[Any] | None
    normals: NDArray[np.float64] | None


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code)
    has_list: bool


def read_ply(path: Path) -> CloudArrays:
    with path.open("rb") as f:
        magic = f.readline()
        if magic.strip() != b"ply":
            raise InputFileError(path, "not a PLY file (the first line is not 'ply')")
        fmt: str | None = None
        elements: list[_PlyElement] = []
        for raw in _header_lines(f, path, b"end_header"):
            words = raw.split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                if len(words) < 2 or words[1] not in (
                    "ascii",
                    "binary_little_endian",
                    "binary_big_endian",
                ):
                    raise InputFileError(path, f"malformed PLY header: bad format line {raw!r}")
                fmt = words[1]
            elif words[0] == "element":
                if len(words) != 3 or not words[2].isdigit():
                    raise InputFileError(path, f"malformed PLY header: bad element line {raw!r}")
                elements.append(_PlyElement(words[1], int(words[2]), [], False))
            elif words[0] == "property":
                if not elements:
                    raise InputFileError(path, "malformed PLY header: property before element")
                if len(words) >= 2 and words[1] == "list":
                    elements[-1].has_list = True
                    continue
                if len(words) != 3 or words[1] not in _PLY_TYPES:
                    raise InputFileError(path, f"malformed PLY header: bad property {raw!r}")
                elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputFileError(path, f"malformed PLY header: unknown line {raw!r}")
        if fmt is None:
            raise InputFileError(path, "malformed PLY header: no format line")
        vertex_pos = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
        if vertex_pos is None:
            raise InputFileError(path, "PLY header has no 'vertex' element")
        vertex = elements[vertex_pos]
        if vertex.has_list:
            raise InputFileError(path, "PLY vertex element has list properties (unsupported)")
        names = [n for n, _ in vertex.properties]
        missing = [c for c in ("x", "y", "z") if c not in names]
        if missing:
            raise InputFileError(path, f"PLY vertex element lacks {'/'.join(missing)}")
        before = elements[:vertex_pos]
        if fmt == "ascii":
            skip_lines = sum(e.count for e in before)
            table = _read_ascii_table(f, path, vertex.count, len(names), skip_lines)
            columns = {n: table[:, i] for i, n in enumerate(names)}
        else:
            if any(e.has_list for e in before):
                raise InputFileError(path, "PLY elements with lists before 'vertex' (unsupported)")
            order = "<" if fmt == "binary_little_endian" else ">"
            for e in before:
                f.seek(e.count * np.dtype([(n, order + t) for n, t in e.properties]).itemsize, 1)
            dtype = np.dtype([(n, order + t) for n, t in vertex.properties])
            data = f.read(dtype.itemsize * vertex.count)
            if len(data) < dtype.itemsize * vertex.count:
                got = len(data) // dtype.itemsize
                raise InputFileError(
                    path, f"truncated: header promises {vertex.count} points, file holds {got}"
                )
            rec = np.frombuffer(data, dtype=dtype)
            columns = {n: rec[n] for n in names}
    return _arrays_from_columns(columns)


def _arrays_from_columns(columns: dict[str, NDArray[np.generic]]) -> CloudArrays:
    xyz = np.column_stack([columns["x"], columns["y"], columns["z"]]).astype(np.float64)
    rgb = None
    for keys in (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ):
        if all(k in columns for k in keys):
            rgb = np.column_stack([columns[k] for k in keys])
            if np.issubdtype(rgb.dtype, np.floating) and rgb.size and rgb.max() <= 1.0:
                rgb = rgb * 255.0
            rgb = np.clip(np.round(rgb.astype(np.float64)), 0, 255).astype(np.uint8)
            break
    normals = None
    if all(k in columns for k in ("nx", "ny", "nz")):
        normals = np.column_stack([columns["nx"], columns["ny"], columns["nz"]]).astype(np.float64)
    return CloudArrays(xyz, rgb, normals)


def _header_lines(f: BinaryIO, path: Path, end: bytes, limit: int = 1000) -> Iterator[str]:
    """Header lines up to (not including) the line ``end``; errors if the file ends first."""
    for _ in range(limit):
        line = f.readline()
        if not line:
            raise InputFileError(path, f"truncated header: no {end.decode()!r} line")
        if line.strip() == end:
            return
        try:
            yield line.decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise InputFileError(path, "malformed header: non-ASCII bytes") from exc
    raise InputFileError(path, f"malformed header: no {end.decode()!r} in {limit} lines")


def _read_ascii_table(
    f: BinaryIO, path: Path, rows: int, cols: int, skip_lines: int = 0
) -> NDArray[np.float64]:
    for _ in range(skip_lines):
        f.readline()
    text = f.read()
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError as exc:
        raise InputFileError(path, "body has values that are not numbers") from exc
    if values.size < rows * cols:
        raise InputFileError(
            path, f"truncated: header promises {rows} points, file holds {values.size // cols}"
        )
    # Anything after the vertices (faces, say) is ignored.
    return values[: rows * cols].reshape(rows, cols)


def read_pcd(path: Path) -> CloudArrays:
    with path.open("rb") as f:
        header: dict[str, list[str]] = {}
        while True:
            line = f.readline()
            if not line:
                raise InputFileError(path, "truncated header: no DATA line")
            try:
                text = line.decode("ascii").strip()
            except UnicodeDecodeError as exc:
                raise InputFileError(path, "not a PCD file (non-ASCII header)") from exc
            if not text or text.startswith("#"):
                continue
            key, *vals = text.split()
            header[key.upper()] = vals
            if key.upper() == "DATA":
                break
            if len(header) > 20:
                raise InputFileError(path, "malformed PCD header: no DATA line")
        try:
            fields = header["FIELDS"]
            sizes = [int(s) for s in header["SIZE"]]
            types = header["TYPE"]
            counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
            points = (
                int(header["POINTS"][0])
                if "POINTS" in header
                else (int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
            )
            data_kind = header["DATA"][0].lower()
        except (KeyError, IndexError, ValueError) as exc:
            raise InputFileError(path, f"malformed PCD header ({exc!r} missing or bad)") from exc
        if not (len(fields) == len(sizes) == len(types) == len(counts)):
            raise InputFileError(path, "malformed PCD header: FIELDS/SIZE/TYPE/COUNT differ")
        missing = [c for c in ("x", "y", "z") if c not in fields]
        if missing:
            raise InputFileError(path, f"PCD has no {'/'.join(missing)} field")
        try:
            dtype = np.dtype(
                [
                    (n, f"<{t.lower()}{s}", (c,)) if c > 1 else (n, f"<{t.lower()}{s}")
                    for n, s, t, c in zip(fields, sizes, types, counts, strict=True)
                ]
            )
        except TypeError as exc:
            raise InputFileError(path, "malformed PCD header: unknown SIZE/TYPE") from exc
        if data_kind == "ascii":
            ncols = sum(counts)
            table = _read_ascii_table(f, path, points, ncols)
            rec = np.zeros(points, dtype=dtype)
            col = 0
            for n, c in zip(fields, counts, strict=True):
                rec[n] = table[:, col] if c == 1 else table[:, col : col + c]
                col += c
        elif data_kind == "binary":
            data = f.read(dtype.itemsize * points)
            if len(data) < dtype.itemsize * points:
                got = len(data) // dtype.itemsize
                raise InputFileError(
                    path, f"truncated: header promises {points} points, file holds {got}"
                )
            rec = np.frombuffer(data, dtype=dtype)
        elif data_kind == "binary_compressed":
            return _read_with_open3d(path)
        else:
            raise InputFileError(path, f"unknown PCD DATA kind {data_kind!r}")
    columns: dict[str, NDArray[np.generic]] = {
        n: rec[n] for n in fields if counts[fields.index(n)] == 1
    }
    if "rgb" in fields or "rgba" in fields:
        name = "rgb" if "rgb" in fields else "rgba"
        packed = np.ascontiguousarray(rec[name]).view(np.uint32)
        columns["red"] = ((packed >> 16) & 0xFF).astype(np.uint8)
        columns["green"] = ((packed >> 8) & 0xFF).astype(np.uint8)
        columns["blue"] = (packed & 0xFF).astype(np.uint8)
    for a, b in (("normal_x", "nx"), ("normal_y", "ny"), ("normal_z", "nz")):
        if a in columns:
            columns[b] = columns[a]
    return _arrays_from_columns(columns)


def _read_with_open3d(path: Path) -> CloudArrays:
    return arrays_from_open3d(open3d().io.read_point_cloud(str(path)))


def arrays_from_open3d(pcd: o3d.geometry.PointCloud) -> CloudArrays:
    """The arrays of an Open3D cloud, copied (colours from [0, 1] floats to 0..255 bytes)."""
    xyz = np.asarray(pcd.points, dtype=np.float64)
    rgb = np.round(np.asarray(pcd.colors) * 255.0).astype(np.uint8) if pcd.has_colors() else None
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    return CloudArrays(xyz.copy(), rgb, None if normals is None else normals.copy())


def read_npz(path: Path) -> CloudArrays:
    try:
        with np.load(path, allow_pickle=False) as z:
            if "xyz" not in z:
                raise InputFileError(path, "NPZ has no 'xyz' array")
            xyz = z["xyz"]
            rgb = z.get("rgb")
            normals = z.get("normals")
    except InputFileError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputFileError(path, f"not a readable NPZ archive ({exc})") from exc
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputFileError(path, f"'xyz' must have shape (N, 3), got {xyz.shape}")
    return CloudArrays(xyz, rgb, normals)


FLOAT32_SAFE_M = 1000.0
"""Clouds within this many metres of the origin are written with float32 coordinates (at most
61 um rounding), which every PLY/PCD reader takes (PCL's PLY reader loads doubles as zeros);
farther ones, such as long stitched rows in a world frame, are written as double."""


def _coordinate_type(cloud: CloudArrays) -> tuple[str, str]:
    """(PLY type name, numpy type) for the coordinates of ``cloud``."""
    if len(cloud.xyz) == 0 or float(np.abs(cloud.xyz).max()) < FLOAT32_SAFE_M:
        return "float", "<f4"
    return "double", "<f8"


def write_ply(cloud: CloudArrays, f: BinaryIO, binary: bool) -> None:
    ply_type, np_type = _coordinate_type(cloud)
    lines = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        "comment written by stalkbot; units: metres",
        f"element vertex {len(cloud.xyz)}",
        f"property {ply_type} x",
        f"property {ply_type} y",
        f"property {ply_type} z",
    ]
    fields: list[tuple[str, str]] = [("x", np_type), ("y", np_type), ("z", np_type)]
    if cloud.rgb is not None:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.normals is not None:
        lines += ["property float nx", "property float ny", "property float nz"]
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    lines.append("end_header")
    f.write(("\n".join(lines) + "\n").encode("ascii"))
    rec = np.empty(len(cloud.xyz), dtype=fields)
    rec["x"], rec["y"], rec["z"] = cloud.xyz.T
    if cloud.rgb is not None:
        rec["red"], rec["green"], rec["blue"] = cloud.rgb.T
    if cloud.normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = cloud.normals.T
    if binary:
        f.write(rec.tobytes())
    else:
        _write_ascii_rows(f, rec)


def _write_ascii_rows(f: BinaryIO, rec: NDArray[np.void]) -> None:
    assert rec.dtype.names is not None
    fmt = " ".join("%d" if rec.dtype[n].kind == "u" else "%.9g" for n in rec.dtype.names)
    table = np.column_stack([rec[n].astype(np.float64) for n in rec.dtype.names])
    np.savetxt(f, table, fmt=fmt)


def write_pcd(cloud: CloudArrays, f: BinaryIO, binary: bool) -> None:
    _, np_type = _coordinate_type(cloud)
    size = str(np.dtype(np_type).itemsize)
    names = ["x", "y", "z"]
    sizes = [size, size, size]
    types = ["F", "F", "F"]
    fields: list[tuple[str, str]] = [("x", np_type), ("y", np_type), ("z", np_type)]
    if cloud.rgb is not None:
        names.append("rgb")
        sizes.append("4")
        types.append("U")
        fields.append(("rgb", "<u4"))
    if cloud.normals is not None:
        names += ["normal_x", "normal_y", "normal_z"]
        sizes += ["4", "4", "4"]
        types += ["F", "F", "F"]
        fields += [("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")]
    header = [
        "# .PCD v0.7 - written by stalkbot; units: metres",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(sizes),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {len(cloud.xyz)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(cloud.xyz)}",
        f"DATA {'binary' if binary else 'ascii'}",
    ]
    f.write(("\n".join(header) + "\n").encode("ascii"))
    rec = np.empty(len(cloud.xyz), dtype=fields)
    rec["x"], rec["y"], rec["z"] = cloud.xyz.T
    if cloud.rgb is not None:
        c = cloud.rgb.astype(np.uint32)
        rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    if cloud.normals is not None:
        rec["normal_x"], rec["normal_y"], rec["normal_z"] = cloud.normals.T
    if binary:
        f.write(rec.tobytes())
    else:
        _write_ascii_rows(f, rec)
