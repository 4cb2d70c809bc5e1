"""The pure parts of a batch of detection runs: the key a finished run is found by, and the
estimate of the time a batch has left.

A run is the same run when its dataset, its pipeline and its validated parameters are the
same: :func:`run_key` hashes the dataset's checksum (the SHA-256 of its manifest), the
pipeline's name and the parameters as canonical JSON (keys sorted, no spaces), so a batch that
resumes finds what an interrupted one finished, whatever order the datasets come in and however
the parameter file was written. The server keeps the key on each run (``server/services/batch/``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel


def canonical_json(value: Any) -> str:
    """``value`` as JSON with sorted keys and no spaces: equal values, equal text."""
    if isinstance(value, BaseModel):
        value = value.model_dump(mode="json")
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_key(dataset_sha256: str, pipeline: str, params: Any) -> str:
    """The key of a run of ``pipeline`` with ``params`` (a model or JSON-able) on the dataset
    whose manifest has checksum ``dataset_sha256``: 64 hex digits."""
    text = "\n".join((dataset_sha256, pipeline, canonical_json(params)))
    return hashlib.sha256(text.encode()).hexdigest()


class Eta:
    """The time a batch of ``total`` items has left, from the rate at which items have ended
    since the first one started (items resumed from the store end at once and are left out of
    the rate, or a resumed batch would promise far too little)."""

    def __init__(self, total: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.clock = total, clock
        self.start = clock()
        self.ended = 0
        self.timed = 0

    def end(self, *, timed: bool = True) -> None:
        """One item ended: ``timed`` if it ran (False: skipped, found in the store)."""
        self.ended += 1
        self.timed += int(timed)

    @property
    def fraction(self) -> float:
        return self.ended / self.total if self.total else 1.0

    def seconds_left(self) -> float | None:
        """None until an item has run; 0 when all have ended."""
        left = self.total - self.ended
        if left <= 0:
            return 0.0
        if self.timed == 0:
            return None
        return (self.clock() - self.start) / self.timed * left

    def text(self) -> str:
        """``3/6 datasets, 12 s left`` (or ``estimating`` before the first has run)."""
        left = self.seconds_left()
        eta = "estimating" if left is None else f"{left:.0f} s left"
        return f"{self.ended}/{self.total} datasets, {eta}"
