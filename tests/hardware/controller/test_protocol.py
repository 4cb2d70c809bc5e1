"""The controller's wire protocol: lines in pieces and in bursts, packed arrays, commands
validated with a one-line reason, NaN refused on the way out."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from hardware.controller.protocol import (
    COMMAND,
    LineBuffer,
    Measure,
    command_error,
    encode,
    pack_array,
    unpack_array,
)


def test_lines_arrive_in_pieces_and_in_bursts() -> None:
    inbox = LineBuffer()
    assert inbox.feed(b'{"a": ') == []
    assert inbox.feed(b'1}\n{"b": 2}\n{"c"') == [b'{"a": 1}', b'{"b": 2}']
    assert inbox.feed(b": 3}\n\n") == [b'{"c": 3}']


def test_a_line_past_the_limit_is_refused() -> None:
    inbox = LineBuffer(max_bytes=10)
    with pytest.raises(ValueError, match="longer than 10 bytes"):
        inbox.feed(b"x" * 11)


def test_packed_arrays_round_trip_exactly() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 3))
    packed = json.loads(json.dumps(pack_array(a)))
    assert packed["shape"] == [7, 3]
    np.testing.assert_array_equal(unpack_array(packed), a)
    sizes = unpack_array(pack_array([2, 5], dtype="<i8"))
    assert sizes.dtype == np.int64 and sizes.tolist() == [2, 5]


def test_commands_are_validated_with_a_reason() -> None:
    m = COMMAND.validate_python({"op": "measure", "id": 4, "target_robot_m": [0, 0.4, 0.6]})
    assert isinstance(m, Measure) and m.target_robot_m == (0.0, 0.4, 0.6)
    bad = [
        ({"op": "measure", "id": 1, "target_robot_m": [0, float("nan"), 0.6]}, "finite"),
        ({"op": "jog", "id": 1, "joint": 4, "delta": 0.1}, "joint"),
        ({"op": "jog", "id": 1, "joint": 0, "delta": 0.9}, "delta"),
        ({"op": "fly", "id": 1}, "op"),
        ({"op": "move", "id": 1, "x_m": 1.0, "speed": 9}, "speed"),
    ]
    for raw, word in bad:
        with pytest.raises(ValidationError) as err:
            COMMAND.validate_python(raw)
        assert word in command_error(err.value), (raw, command_error(err.value))


def test_encode_refuses_nan() -> None:
    assert encode({"x": 1.5}) == b'{"x":1.5}\n'
    with pytest.raises(ValueError):
        encode({"x": float("nan")})
