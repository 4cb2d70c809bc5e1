"""What a tuning study searches: its settings (:class:`TuneParams`) and the search space, read
from the pipeline's parameter model.

A searched field is named by its path in the model (``"slices.noise_factor"``). Its range
comes from the model: the pydantic bounds (``gt``/``ge``/``lt``/``le``) of the field, narrowed to
a factor ``spread`` around the starting value (``start / spread`` .. ``start * spread``, default
3). Narrowed even where the model bounds both sides: a model's bounds say what is valid, not
what is sensible (pipeline B's cone angle may be anything below 1.5 rad), and a study of a few
dozen trials spent on far-off values learns nothing. A field with no bound on one side gets
its range from the factor alone. Floats are searched on a log scale (the factor range is
multiplicative), integers as integers, booleans and ``Literal`` choices as categories. A field
whose starting value is 0 or None (a switched-off option) has no scale to search around: it
is searched over its model bounds when both are finite, and refused otherwise.

The default fields (each pipeline's ``tune_fields``, :mod:`pipeline.registry`) are the few
that decide what each pipeline finds, so that a study of 20 trials can move them:

- pipeline B (stalks): the histogram thresholds of the start's threshold mode (which bins are
  stalk: the published set's false stalks are clutter above its thresholds), Table 6.1's line
  search (cone angle theta, inlier distance rho, inliers_min, the base slices) and the cheap
  switches of our improved set (MSAC scoring, best line first, refit, region heights, the
  densest-spot centroid). Left out: the slice geometry (it changes what ``min_inliers`` and
  ``base_slices`` mean; their ranges end at the start's slice count, the entry's ``tune_caps``),
  the ground and the normals (rarely what goes wrong), the voxel size (speed, not quality).
- pipeline A (cylinder): the RANSAC tolerances (axis angle, inlier distance, vote radius,
  normal angle, arc) and the inliers a cylinder needs; not the iteration counts (time).
- pipeline C (grasp): the normal and colour pruning, the histogram factors, the grouping
  of centroids into stalks and the neighbour tests; not the stitching (its own benchmark).
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal

import annotated_types as at
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import StalkbotError
from pipeline.registry import PIPELINES
from pipeline.results import PipelineName, first_validation_error

Metric = Literal[tuple(dict.fromkeys(m for p in PIPELINES.values() for m in p.metrics))]  # type: ignore[valid-type]
"""What a trial scores: one of its pipeline's ``metrics`` (:mod:`pipeline.registry`): the
stalks' F1 against the labels (pipelines A, B), or the grasp points' precision, coverage
(share of labelled stalks with a correct point) or the harmonic mean of the two (pipeline
C)."""
Engine = Literal["local", "ray"]

MAX_TRIALS = 500
"""Most trials one study may run (the API refuses more)."""


class TuneParams(BaseModel):
    """A tuning study: ``trials`` trials of ``pipeline`` scored by ``metric`` (None: F1 for A
    and B, ``grasp_f1`` for C) on the labelled clouds less a ``held_out`` share of them (at
    least one cloud, chosen once with ``seed``, which also seeds the sampler); ``fields`` to
    search (None: the pipeline's, :meth:`~pipeline.registry.Pipeline.search_fields`) within
    a factor ``spread`` of the start; Optuna's TPE sampler after ``startup_trials`` random
    ones; on the ``local`` engine one trial at a time, on ``ray`` ``workers`` at once; a trial
    stops after ``trial_timeout_s``."""

    model_config = ConfigDict(extra="forbid")

    pipeline: PipelineName = "stalks"
    trials: int = Field(20, ge=1, le=MAX_TRIALS)
    metric: Metric | None = None
    held_out: float = Field(
        1 / 3, strict=True, gt=0.0, lt=1.0, description="share of clouds kept out"
    )
    seed: int = Field(0, ge=0, le=2**32 - 1)
    fields: list[str] | None = Field(None, max_length=64)
    spread: float = Field(
        3.0, strict=True, gt=1.0, le=100.0, description="search start/spread..start*spread"
    )
    startup_trials: int = Field(5, ge=1, le=MAX_TRIALS, description="random trials before TPE")
    engine: Engine = "local"
    workers: int = Field(2, ge=1, le=64, description="trials at once on the ray engine")
    trial_timeout_s: float = Field(600.0, strict=True, gt=0.0, le=86_400.0)

    @model_validator(mode="after")
    def _metric_fits(self) -> TuneParams:
        metrics = PIPELINES[self.pipeline].metrics
        if self.metric is not None and self.metric not in metrics:
            raise ValueError(
                f"metric {self.metric} does not score pipeline {self.pipeline}: use "
                f"{' or '.join(metrics)}"
            )
        return self

    def scored_by(self) -> Metric:
        """The metric, the pipeline's own when none was named."""
        if self.metric is not None:
            return self.metric
        return PIPELINES[self.pipeline].metrics[0]  # type: ignore[return-value]


@dataclass(frozen=True)
class Dimension:
    """One searched field: its path, kind and range (or choices)."""

    path: str
    kind: Literal["float", "int", "categorical"]
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple[Any, ...] = ()

    def distribution(self) -> Any:
        """The Optuna distribution of this dimension."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "categorical":
            return CategoricalDistribution(list(self.choices))
        if self.kind == "int":
            return IntDistribution(int(self.low or 0), int(self.high or 0))
        return FloatDistribution(float(self.low or 0.0), float(self.high or 0.0), log=self.log)

    def describe(self) -> dict[str, Any]:
        if self.kind == "categorical":
            return {"path": self.path, "kind": self.kind, "choices": list(self.choices)}
        return {"path": self.path, "kind": self.kind, "low": self.low, "high": self.high,
                "log": self.log}  # fmt: skip


def _value(model: BaseModel, path: str) -> Any:
    obj: Any = model
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _field(model: BaseModel, path: str) -> tuple[Any, Any]:
    """(FieldInfo, value) of ``path`` in ``model``; a one-line error for an unknown path."""
    obj: Any = model
    parts = path.split(".")
    for i, part in enumerate(parts):
        if not isinstance(obj, BaseModel) or part not in type(obj).model_fields:
            where = ".".join(parts[:i]) or type(model).__name__
            raise StalkbotError(f"cannot search {path!r}: {where} has no field {part!r}")
        info = type(obj).model_fields[part]
        obj = getattr(obj, part)
    return info, obj


def _bounds(info: Any) -> tuple[float, float, bool, bool]:
    """(low, high, low open, high open) of a field's pydantic bounds (infinite if none)."""
    lo, hi, lo_open, hi_open = -math.inf, math.inf, False, False
    for m in info.metadata:
        if isinstance(m, at.Gt):
            lo, lo_open = float(m.gt), True  # type: ignore[arg-type]
        elif isinstance(m, at.Ge):
            lo = float(m.ge)  # type: ignore[arg-type]
        elif isinstance(m, at.Lt):
            hi, hi_open = float(m.lt), True  # type: ignore[arg-type]
        elif isinstance(m, at.Le):
            hi = float(m.le)  # type: ignore[arg-type]
    return lo, hi, lo_open, hi_open


def dimension(
    model: BaseModel, path: str, spread: float, cap: tuple[str, int] | None = None
) -> Dimension:
    """The search dimension of field ``path`` of ``model`` (the start), as the module says;
    ``cap``: the upper end is at most that field of the start plus the offset."""
    info, value = _field(model, path)
    if isinstance(value, BaseModel) or (value is None and info.annotation is None):
        raise StalkbotError(f"cannot search {path!r}: it is not a number, switch or choice")
    if isinstance(value, bool):
        return Dimension(path, "categorical", choices=(False, True))
    literal = [a for a in _flatten(info.annotation) if typing.get_origin(a) is Literal]
    if literal:
        return Dimension(path, "categorical", choices=typing.get_args(literal[0]))
    numeric = {int, float} & set(_flatten(info.annotation))
    if not numeric:
        raise StalkbotError(f"cannot search {path!r}: it is not a number, switch or choice")
    is_int = numeric == {int}
    lo, hi, lo_open, hi_open = _bounds(info)
    if cap is not None:
        hi = min(hi, float(_value(model, cap[0])) + cap[1])
    if value is None or value == 0:
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise StalkbotError(
                f"cannot search {path!r}: it is {value} (off) in the starting parameters and "
                "its model has no two-sided bounds to search between"
            )
        low, high = lo, hi
    else:
        a, b = float(value) / spread, float(value) * spread
        low, high = max(min(a, b), lo), min(max(a, b), hi)
    if not (math.isfinite(low) and math.isfinite(high)):
        raise StalkbotError(f"cannot search {path!r}: its range {low}..{high} is not finite")
    if is_int:
        low_i = math.ceil(low + (1 if lo_open and low == lo else 0))
        high_i = math.floor(high - (1 if hi_open and high == hi else 0))
        if value is not None:  # rounding keeps the start inside
            low_i, high_i = min(low_i, int(value)), max(high_i, int(value))
        if low_i >= high_i:
            raise StalkbotError(f"cannot search {path!r}: its range is the one value {low_i}")
        return Dimension(path, "int", low=low_i, high=high_i)
    # An open bound is nudged inside: Optuna's ranges are closed.
    eps = 1e-9 * max(1.0, abs(high - low))
    low = low + eps if lo_open and low == lo else low
    high = high - eps if hi_open and high == hi else high
    return Dimension(path, "float", low=low, high=high, log=low > 0)


def _flatten(annotation: Any) -> list[Any]:
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return [a for x in args for a in _flatten(x)]
    return [annotation]


def search_space(
    start: BaseModel, pipeline: str, fields: list[str] | None, spread: float
) -> list[Dimension]:
    """The dimensions a study searches from ``start``; a one-line error for a field it cannot."""
    entry = PIPELINES[pipeline]
    names = fields if fields is not None else entry.search_fields(start)
    if not names:
        raise StalkbotError("no fields to search")
    if len(set(names)) != len(names):
        raise StalkbotError("a field is named twice in the fields to search")
    return [dimension(start, name, spread, entry.tune_caps.get(name)) for name in names]


def start_values(start: BaseModel, space: list[Dimension]) -> dict[str, Any]:
    """The start's value of each dimension (the study's first, enqueued trial)."""
    out: dict[str, Any] = {}
    for d in space:
        v = _value(start, d.path)
        if v is None or (d.kind != "categorical" and not (d.low <= v <= d.high)):  # type: ignore[operator]
            continue  # a switched-off start: the sampler draws this one
        out[d.path] = v
    return out


def with_values(start: BaseModel, values: dict[str, Any]) -> BaseModel:
    """``start`` with each searched path set to its value and validated; a
    :class:`StalkbotError` names a combination the model refuses (alpha above beta ...)."""
    data = start.model_dump()
    for path, v in values.items():
        *parents, last = path.split(".")
        node = data
        for p in parents:
            node = node[p]
        node[last] = v
    try:
        return type(start).model_validate(data)
    except ValidationError as exc:
        raise StalkbotError(f"parameters out of the model: {first_validation_error(exc)}") from exc
