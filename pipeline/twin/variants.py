"""Named twin fields: today's field and mixes of the hard cases (issue 16).

A variant is a set of :class:`pipeline.twin.params.FieldParams` values (everything else as its
defaults); :func:`variant_params` makes the :class:`pipeline.twin.params.TwinParams` of one,
and ``stalkbot twin generate --variant NAME`` generates with it. ``mixed`` is the default mix:
the defaults of :class:`FieldParams`, realistic (chosen, not measured) rates of all three hard
cases. The per-seed variation (:class:`pipeline.twin.params.VariationParams`) applies to
every variant as to the defaults; it touches none of the hard cases' settings.

Importing this module is cheap: it needs only the parameter models (:mod:`pipeline.twin.params`),
not the field or the renderer.
"""

from __future__ import annotations

from typing import Any

from pipeline.errors import StalkbotError
from pipeline.twin.params import HARD_CASES, FieldParams, TwinParams

_NONE: dict[str, Any] = dict.fromkeys(HARD_CASES, 0.0)
_DEFAULT = FieldParams()

VARIANT_FIELDS: dict[str, dict[str, Any]] = {
    "baseline": dict(_NONE),
    "leaves": {**_NONE, "standing_leaf_probability": 0.5},
    "clumps": {**_NONE, "clump_probability": _DEFAULT.clump_probability},
    "stretches": {**_NONE, "hidden_stalk_probability": 0.15},
    "mixed": {},
}
"""Each variant's field settings that differ from :class:`FieldParams`' defaults."""

VARIANTS: dict[str, str] = {
    "baseline": "the field before the hard cases: none of them",
    "leaves": "standing leaves beside half the plants' stalks, no other hard case",
    "clumps": "tight clumps for a third of the plants, no other hard case",
    "stretches": "15 % of the row-0 stalks hidden but for a 10-25 cm window, nothing else "
    "(the blades hiding one hide part of its neighbours too)",
    "mixed": "the default mix: standing leaves (15 % of plants, half of them pale), clumps (a "
    "third), hidden stalks (5 % of row 0, about 12 % of it mostly hidden)",
}
"""Variant name: what it is (for the command line's help)."""

DEFAULT_VARIANT = "mixed"


def known_variant(name: str) -> str:
    """``name``, if it names a variant; else a ``ValueError`` listing them (what the request
    and benchmark models' validators raise)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; use one of {', '.join(VARIANTS)}")
    return name


def variant_splits(
    variants: list[str], train_seed: int, train_scenes: int, seed: int, scenes: int
) -> list[tuple[str, str, list[int]]]:
    """(variant, split, seeds) of every group of scenes a benchmark reports apart: each
    variant's ``train_scenes`` training seeds from ``train_seed``, then its ``scenes`` held-out
    ones from ``seed`` (a split of none is left out)."""
    out = []
    for v in variants:
        if train_scenes:
            out.append((v, "train", list(range(train_seed, train_seed + train_scenes))))
        if scenes:
            out.append((v, "held_out", list(range(seed, seed + scenes))))
    return out


def variant_field(name: str) -> FieldParams:
    """The field settings of variant ``name``; an unknown name is a :class:`StalkbotError`
    listing the known ones."""
    try:
        return FieldParams(**VARIANT_FIELDS[known_variant(name)])
    except ValueError as e:
        raise StalkbotError(str(e)) from None


def variant_params(name: str) -> TwinParams:
    """All generation settings of variant ``name`` (defaults but for its field)."""
    return TwinParams(field=variant_field(name))
