"""The controller's wire protocol: one JSON object per line over a TCP connection.

A client opens with ``hello`` (the protocol version and, when the controller asks for one, its
token); every command carries an ``id`` the client chose and is answered by an ``ack`` with
the same id, at once: accepted (``ok`` true) or refused with the reason (``error``). A motion
(``move``, ``sweep``, ``jog``, ``measure``) that was accepted later sends ``progress`` messages
and ends with one ``done`` (``ok`` and its ``result``, or ``error`` with the ``kind`` of
ending: ``refused``, ``stopped``, ``cancelled``) and the ``snapshot`` of the robot as the motion
left it, as an ``ack`` carries the one it was accepted in. Unasked, the controller streams ``state``
snapshots (the robot, the loop's health) at the state rate and every supervisor ``event``.

Numeric arrays (a reading's force trace, its joint record) travel as base64 of their bytes
(:func:`pack_array`): ``json.dumps`` of ten thousand floats holds the interpreter for
milliseconds, which the control loop of the same process would feel.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter

PROTOCOL_VERSION = 1
MAX_LINE_BYTES = 64 * 1024 * 1024
"""A message longer than this is a broken peer: the connection is closed."""

MOTIONS = ("move", "sweep", "jog", "measure")
"""Commands that run on the control loop and end with a ``done`` message."""


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Finite = Annotated[float, AfterValidator(_finite)]
Vec3 = tuple[Finite, Finite, Finite]


class _Command(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: int = Field(ge=0)


class Hello(_Command):
    op: Literal["hello"]
    version: int
    token: str | None = None
    name: str = Field("client", max_length=100, description="who connects, for the log")


class Estop(_Command):
    op: Literal["estop"]
    detail: str = Field("", max_length=500)


class Heartbeat(_Command):
    op: Literal["heartbeat"]


class Reset(_Command):
    op: Literal["reset"]


class Loop(_Command):
    """The loop's histograms (:meth:`hardware.controller.loop_stats.LoopStats.histograms`)."""

    op: Literal["loop"]


class Cancel(_Command):
    op: Literal["cancel"]
    motion: int = Field(ge=0, description="the id of the motion command to stop")


class Move(_Command):
    """Drive along the row to ``x_m`` (world x, m); the arm stays home."""

    op: Literal["move"]
    x_m: Finite


class Sweep(_Command):
    """The mast camera's sweep: drive ``distance_m`` forward along the row."""

    op: Literal["sweep"]
    distance_m: Finite = Field(ge=0.0, le=10.0)


class Jog(_Command):
    """Move joint 0 (the stage, m), 1 (shoulder, rad) or 2 (elbow, rad) by ``delta``."""

    op: Literal["jog"]
    joint: int = Field(ge=0, le=2)
    delta: Finite = Field(ge=-0.5, le=0.5)


class Measure(_Command):
    """The penetrometer routine on ``target_robot_m`` (robot frame, m)."""

    op: Literal["measure"]
    target_robot_m: Vec3


class Packed(BaseModel):
    """A numeric array as :func:`pack_array` writes it."""

    model_config = ConfigDict(extra="forbid")

    dtype: Literal["<f8", "<i8"]
    shape: list[int] = Field(max_length=4)
    b64: str

    def array(self) -> np.ndarray:
        try:
            return unpack_array(self.model_dump())
        except ValueError as exc:
            raise ValueError(f"a packed array does not match its shape: {exc}") from exc


class SetField(_Command):
    """Stand the simulated robot in a twin field (world frame, m) at ``x_m`` along the row
    (``None``: where it is, kept within the row). ``stalks`` is (S, 8): base x y z, top x y z,
    radius m, rind strength N; the leaves' centre lines are ``leaf_points`` (P, 3) cut into
    ``leaf_sizes`` (L,) points each; ``ground`` is (G, 2): x rising along the row, the ground's
    height there at y = 0."""

    op: Literal["field"]
    dataset_id: int
    profile: str = Field(max_length=40)
    x_range_m: tuple[Finite, Finite]
    stalks: Packed
    leaf_points: Packed
    leaf_sizes: Packed
    ground: Packed
    x_m: Finite | None = None


class Place(_Command):
    """Put the robot at ``pose`` (T_world_robot, 4x4 row-major) without moving it: a capture's
    rendered frames say where it really stands."""

    op: Literal["place"]
    pose: list[list[Finite]] = Field(min_length=4, max_length=4)


Command = Annotated[
    Hello
    | Estop
    | Heartbeat
    | Reset
    | Loop
    | Cancel
    | Move
    | Sweep
    | Jog
    | Measure
    | SetField
    | Place,
    Field(discriminator="op"),
]
COMMAND = TypeAdapter(Command)


def command_error(exc: Exception) -> str:
    """One line saying what was wrong with a command (a pydantic error or bad JSON)."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        parts = []
        for e in errors()[:3]:
            where = ".".join(str(p) for p in e.get("loc", ()) if not isinstance(p, int))
            parts.append(f"{where or 'message'}: {e.get('msg', '')}")
        return "; ".join(parts)
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def encode(message: dict[str, Any]) -> bytes:
    """One message as a line of JSON (NaN refused: it is not JSON)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def pack_array(values: Any, dtype: str = "<f8") -> dict[str, Any]:
    """A numeric array as ``{"dtype", "shape", "b64"}`` (its bytes in base64)."""
    a = np.ascontiguousarray(np.asarray(values, dtype=dtype))
    return {"dtype": dtype, "shape": list(a.shape), "b64": base64.b64encode(a.data).decode()}


def unpack_array(packed: dict[str, Any]) -> np.ndarray:
    """The array of :func:`pack_array`."""
    raw = base64.b64decode(packed["b64"])
    return np.frombuffer(raw, dtype=np.dtype(packed["dtype"])).reshape(packed["shape"])


class LineBuffer:
    """Bytes in, whole lines out (a message may arrive in pieces or several at once)."""

    def __init__(self, max_bytes: int = MAX_LINE_BYTES) -> None:
        self._buf = bytearray()
        self._max = max_bytes

    def feed(self, data: bytes) -> list[bytes]:
        """The whole lines ``data`` completes; raises ValueError past ``max_bytes`` unended."""
        self._buf += data
        if b"\n" not in data:
            if len(self._buf) > self._max:
                raise ValueError(f"a message longer than {self._max} bytes")
            return []
        *lines, rest = self._buf.split(b"\n")
        self._buf = bytearray(rest)
        return [bytes(line) for line in lines if line.strip()]


EndKind = Literal["refused", "stopped", "cancelled"]
"""How a motion ended without its result: refused before it moved, stopped by an e-stop, a
fault or a lost link, or cancelled by its client."""
