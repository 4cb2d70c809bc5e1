"""What the MCAP export tests share: reading a file back with the ``mcap`` reader
(:func:`read_back`), each message decoded through its channel's own schema (:func:`decoded`),
a foxglove.PointCloud's packed points as a numpy array (:func:`cloud_points`), and a small
recorded dataset to export (:func:`make_dataset`).

Just enough protobuf for that: an MCAP ``protobuf`` schema is a serialized
``FileDescriptorSet``, read here (itself protobuf) for each message's field names, numbers and
types, then messages are decoded by them into dicts, so the tests decode what the Foxglove SDK
wrote with the schema it wrote, without a protobuf runtime (not a stalkbot dependency). Proto3
only: singular fields, repeated ones (packed or not), nested messages, enums as numbers; no
groups, maps are lists of entries. Fields left at zero are absent, as proto3 writes them.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from pipeline.cloud import PointCloud, write_cloud
from pipeline.twin.dataset import (
    MANIFEST,
    FrameModel,
    JointStates,
    Manifest,
    TwinDataset,
    load_dataset,
    write_joint_states,
)

VARINT, I64, LEN, I32 = 0, 1, 2, 5
REPEATED = 3
MESSAGE, BYTES, STRING = 11, 12, 9
FIXED = {1: ("<d", 8), 2: ("<f", 4), 6: ("<Q", 8), 7: ("<I", 4), 15: ("<i", 4), 16: ("<q", 8)}


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def wire_fields(buf: bytes) -> Iterator[tuple[int, int, Any]]:
    """``(field number, wire type, raw value)`` of each field of a serialized message."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == VARINT:
            value, i = _varint(buf, i)
        elif wire == I64:
            value, i = buf[i : i + 8], i + 8
        elif wire == LEN:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        elif wire == I32:
            value, i = buf[i : i + 4], i + 4
        else:
            raise ValueError(f"wire type {wire} is not supported")
        yield number, wire, value


def message_types(descriptor_set: bytes) -> dict[str, dict[int, tuple[str, int, int, str]]]:
    """Full name of each message type -> {number: (field name, label, type, type name)}."""
    types: dict[str, dict[int, tuple[str, int, int, str]]] = {}

    def walk(desc: bytes, scope: str) -> None:
        name, fields, nested = "", {}, []
        for number, _, value in wire_fields(desc):
            if number == 1:
                name = value.decode()
            elif number == 2:
                f = {n: v for n, _, v in wire_fields(value)}
                fields[f[3]] = (f[1].decode(), f.get(4, 1), f[5], f.get(6, b"").decode())
            elif number == 3:
                nested.append(value)
        full = f"{scope}.{name}"
        types[full] = fields
        for d in nested:
            walk(d, full)

    for number, _, file_desc in wire_fields(descriptor_set):
        if number != 1:
            continue
        parts = dict((n, v) for n, _, v in wire_fields(file_desc) if n == 2)
        package = parts.get(2, b"").decode()
        for n, _, msg in wire_fields(file_desc):
            if n == 4:
                walk(msg, f".{package}" if package else "")
    return types


def _scalar(kind: int, wire: int, raw: Any) -> Any:
    if kind in FIXED:
        return struct.unpack(FIXED[kind][0], raw)[0]
    if kind == 8:
        return bool(raw)
    if kind in (17, 18):  # zigzag
        return (raw >> 1) ^ -(raw & 1)
    if kind in (3, 5) and raw >= 1 << 63:
        return raw - (1 << 64)
    return raw


def decode(buf: bytes, type_name: str, types: dict[str, Any]) -> dict[str, Any]:
    """A serialized message of ``type_name`` (e.g. ``.foxglove.PointCloud``) as a dict: repeated
    fields as lists, absent singular fields absent."""
    out: dict[str, Any] = {}
    fields = types[type_name]
    for number, wire, raw in wire_fields(buf):
        if number not in fields:
            continue
        name, label, kind, sub = fields[number]
        if kind == MESSAGE:
            values = [decode(raw, sub, types)]
        elif kind == STRING:
            values = [raw.decode()]
        elif kind == BYTES:
            values = [bytes(raw)]
        elif wire == LEN:  # packed repeated scalars
            values = []
            if kind in FIXED:
                fmt, size = FIXED[kind]
                values = [
                    struct.unpack(fmt, raw[j : j + size])[0] for j in range(0, len(raw), size)
                ]
            else:
                j = 0
                while j < len(raw):
                    v, j = _varint(raw, j)
                    values.append(_scalar(kind, VARINT, v))
        else:
            values = [_scalar(kind, wire, raw)]
        if label == REPEATED:
            out.setdefault(name, []).extend(values)
        else:
            out[name] = values[-1]
    return out


NUMPY_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}
"""foxglove.PackedElementField numeric types as numpy dtypes."""


class ReadBack:
    """An MCAP file's summary, metadata records and (topic, schema, channel, message) in
    log-time order."""

    def __init__(self, path: Path) -> None:
        with path.open("rb") as f:
            reader = make_reader(f)
            self.summary = reader.get_summary()
            self.messages = [
                (c.topic, s, c, m) for s, c, m in reader.iter_messages(log_time_order=True)
            ]
            self.metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert self.summary is not None and self.summary.statistics is not None

    def topics(self) -> dict[str, tuple[str, str, int]]:
        """topic -> (schema name, message encoding, messages)."""
        counts = self.summary.statistics.channel_message_counts
        return {
            c.topic: (self.summary.schemas[c.schema_id].name, c.message_encoding, counts[c.id])
            for c in self.summary.channels.values()
        }

    def decoded(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """(log time, decoded message) of each message on ``topic``."""
        return [(m.log_time, decoded(s, m)) for t, s, _, m in self.messages if t == topic]


def read_back(path: Path) -> ReadBack:
    return ReadBack(path)


def decoded(schema: Any, message: Any) -> dict[str, Any]:
    """A message decoded by its schema: JSON, or protobuf through the schema's descriptors."""
    if schema.encoding == "jsonschema":
        return json.loads(message.data)  # type: ignore[no-any-return]
    return decode(message.data, f".{schema.name}", message_types(schema.data))


def cloud_points(msg: dict[str, Any]) -> np.ndarray:
    """A decoded foxglove.PointCloud's points as a structured array of its fields."""
    fields = msg["fields"]
    dtype = np.dtype({
        "names": [f["name"] for f in fields],
        "formats": [NUMPY_TYPES[f["type"]] for f in fields],
        "offsets": [f.get("offset", 0) for f in fields],
        "itemsize": msg["point_stride"],
    })  # fmt: skip
    return np.frombuffer(msg["data"], dtype=dtype)


T0_NS = 1_700_000_000_000_000_000
JOINTS = ("base", "shoulder", "elbow")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def make_dataset(root: Path, *, stamps: bool = True, joints: bool = True) -> TwinDataset:
    """Three coloured clouds (different sizes) with turned poses, stamps and joint states."""
    rng = np.random.default_rng(14)
    (root / "frames").mkdir(parents=True)
    frames = []
    for i in range(3):
        n = 400 + 50 * i
        xyz = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (n, 3))
        rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        rel = f"frames/{i:04d}_cloud.ply"
        write_cloud(PointCloud(xyz, rgb), root / rel)
        pose = np.eye(4)
        pose[:3, :3] = random_rotation(rng)
        pose[:3, 3] = [0.1 * i, 0.02, 1.0]
        stamp = T0_NS + i * 250_000_000 if stamps else None
        frames.append(FrameModel(index=i, cloud=rel, pose=pose.tolist(), stamp_ns=stamp))
    js = None
    if joints:
        t = T0_NS + np.arange(6, dtype=np.int64) * 100_000_000
        pos = rng.uniform(-1, 1, (6, 3))
        vel = rng.uniform(-1, 1, (6, 3))
        vel[2, 1] = np.nan  # not given in that sample
        write_joint_states(root / "joint_states.npz", JointStates(t, JOINTS, pos, vel, pos * 0))
        js = "joint_states.npz"
    manifest = Manifest(profile="recorded", frames=frames, joint_states=js)
    (root / MANIFEST).write_text(manifest.model_dump_json())
    return load_dataset(root)
