"""Ground truth for stalks and the scoring of detections against it (thesis 6.2).

Truth format (``truth.json``, written by the twin and by labelling; metres, radians)::

    {"format_version": 1, "frame": "world", "up": [0, 0, 1], "window_m": [0.05, 0.65],
     "min_visible_points": 50,
     "stalks": [{"id": 3, "base": [x, y, z], "top": [x, y, z], "radius": 0.011,
                 "visible_points": 812, ...}]}

``visible_points`` is how many points of the evaluated cloud lie on the stalk; truth stalks with
fewer than ``min_visible_points`` are *optional*: the detector may find them (not a false
positive) or miss them (not a false negative). Extra per-stalk fields (``plant``, ``row``,
``height_m``, ``rind_strength_n``, ``visible_points_per_frame``) are kept.

Matching rule (:func:`match_stalks`): a detection and a truth stalk are a candidate pair when
the angle between their axes is at most ``max_angle_rad`` (0.15 rad) and, at the two heights
25 % and 75 % up the scene window (``window_m`` along ``up``; if absent, the span of the truth
stalks), their axis lines are within ``max_offset_m`` (3 cm) of each other horizontally. The
pair's distance is the mean of the two horizontal offsets. Pairs are taken greedily, nearest
first, each detection and truth stalk used at most once. Matches to required truth stalks are
true positives; matches to optional ones are ignored; unmatched detections are false positives;
unmatched required truth stalks are false negatives.

Grasp points (:func:`score_grasp_points`): a grasp point is correct when it lies within the
true stalk's radius + 15 mm of the true axis segment (3-D distance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline.results import GraspPoint, JsonFile, Stalk, Vec3

TRUTH_FORMAT_VERSION = 1


class TruthStalk(BaseModel):
    """One true stalk: its axis from ``base`` to ``top`` (metres), radius in metres."""

    model_config = ConfigDict(extra="allow")

    id: int
    base: Vec3
    top: Vec3
    radius: float = Field(gt=0.0, description="metres")
    visible_points: int = Field(default=0, ge=0)


class Truth(JsonFile):
    """The true stalks of a scene, in one frame (see the module docstring for the format)."""

    file_kind: ClassVar[str] = "truth file"

    model_config = ConfigDict(extra="allow")

    format_version: int = TRUTH_FORMAT_VERSION
    frame: str = "world"
    up: Vec3 = (0.0, 0.0, 1.0)
    window_m: tuple[float, float] | None = None
    min_visible_points: int = Field(default=50, ge=0)
    stalks: list[TruthStalk] = Field(default_factory=list)

    @field_validator("format_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v > TRUTH_FORMAT_VERSION:
            raise ValueError(f"format_version {v} is newer than this stalkbot understands")
        return v

    def transformed(self, transform: ArrayLike, frame: str) -> Truth:
        """The same truth with every point mapped by a rigid 4x4 ``transform`` into ``frame``."""
        t = np.asarray(transform, dtype=np.float64)

        def m(p: Vec3) -> Vec3:
            q = t[:3, :3] @ np.asarray(p) + t[:3, 3]
            return (float(q[0]), float(q[1]), float(q[2]))

        up_dir = np.asarray(self.up, dtype=np.float64)
        up_dir /= np.linalg.norm(up_dir)
        up = t[:3, :3] @ up_dir
        stalks = [s.model_copy(update={"base": m(s.base), "top": m(s.top)}) for s in self.stalks]
        window = None
        if self.window_m is not None:
            # Heights along up move with the translation's component along up.
            shift = float(t[:3, 3] @ up)
            window = (self.window_m[0] + shift, self.window_m[1] + shift)
        return self.model_copy(
            update={
                "frame": frame,
                "up": (float(up[0]), float(up[1]), float(up[2])),
                "window_m": window,
                "stalks": stalks,
            }
        )


class MatchParams(BaseModel):
    """Tolerances of the one-to-one matching rule (module docstring)."""

    max_angle_rad: float = Field(default=0.15, gt=0.0, le=math.pi / 2)
    max_offset_m: float = Field(default=0.03, gt=0.0)
    grasp_margin_m: float = Field(default=0.015, ge=0.0)


class Scores(BaseModel):
    """Counts and the figures of thesis 6.2: precision, recall, F1."""

    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float

    @staticmethod
    def from_counts(tp: int, fp: int, fn: int) -> Scores:
        # Empty denominators score 1.0: no detections means no wrong ones, no truth none missed.
        precision = tp / (tp + fp) if tp + fp else 1.0
        recall = tp / (tp + fn) if tp + fn else 1.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return Scores(tp=tp, fp=fp, fn=fn, precision=precision, recall=recall, f1=f1)

    def __add__(self, other: Scores) -> Scores:
        return Scores.from_counts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)


class Match(BaseModel):
    detection: int
    truth_id: int
    distance_m: float
    angle_rad: float
    optional: bool


class StalkEvaluation(BaseModel):
    scores: Scores
    matches: list[Match]
    false_positives: list[int]
    missed_truth_ids: list[int]


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _horizontal_at(
    base: NDArray[np.float64], top: NDArray[np.float64], up: NDArray[np.float64], h: float
) -> NDArray[np.float64]:
    """Points where the axis lines (rows of base/top) cross height ``h`` along ``up``, in 3-D.

    A horizontal axis has no such point; it gets NaN and so never matches.
    """
    d = top - base
    dz = d @ up
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (h - base @ up) / dz
    s = np.where(np.abs(dz) > 1e-9, s, np.nan)
    return base + s[:, None] * d


def match_stalks(
    detections: Sequence[Stalk],
    truth: Truth,
    params: MatchParams | None = None,
) -> StalkEvaluation:
    """Match detections to truth one-to-one and score them (rule in the module docstring).

    Both must be in the same frame, the truth's ``up`` giving the vertical.
    """
    p = params or MatchParams()
    up = _unit(np.asarray(truth.up, dtype=np.float64))
    required = np.array([s.visible_points >= truth.min_visible_points for s in truth.stalks])
    if not detections or not truth.stalks:
        fp = list(range(len(detections)))
        missed = [s.id for s, r in zip(truth.stalks, required, strict=True) if r]
        return StalkEvaluation(
            scores=Scores.from_counts(0, len(fp), len(missed)),
            matches=[],
            false_positives=fp,
            missed_truth_ids=missed,
        )
    db = np.array([s.base for s in detections], dtype=np.float64)
    dt = np.array([s.top for s in detections], dtype=np.float64)
    tb = np.array([s.base for s in truth.stalks], dtype=np.float64)
    tt = np.array([s.top for s in truth.stalks], dtype=np.float64)
    if truth.window_m is not None:
        lo, hi = truth.window_m
    else:
        heights = np.concatenate([tb @ up, tt @ up])
        lo, hi = float(heights.min()), float(heights.max())
    h1, h2 = lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)

    cos_angle = np.abs(_unit(dt - db) @ _unit(tt - tb).T)
    angle = np.arccos(np.clip(cos_angle, 0.0, 1.0))
    offsets = []
    for h in (h1, h2):
        dp = _horizontal_at(db, dt, up, h)
        tp_ = _horizontal_at(tb, tt, up, h)
        diff = dp[:, None, :] - tp_[None, :, :]
        diff -= (diff @ up)[..., None] * up  # horizontal part only
        offsets.append(np.linalg.norm(diff, axis=-1))
    off1, off2 = offsets
    distance = 0.5 * (off1 + off2)
    ok = (angle <= p.max_angle_rad) & (off1 <= p.max_offset_m) & (off2 <= p.max_offset_m)
    ok &= np.isfinite(distance)

    matches: list[Match] = []
    used_d: set[int] = set()
    used_t: set[int] = set()
    cand = np.argwhere(ok)
    order = np.argsort(distance[ok], kind="stable")
    for i, j in cand[order]:
        if i in used_d or j in used_t:
            continue
        used_d.add(int(i))
        used_t.add(int(j))
        matches.append(
            Match(
                detection=int(i),
                truth_id=truth.stalks[j].id,
                distance_m=float(distance[i, j]),
                angle_rad=float(angle[i, j]),
                optional=not bool(required[j]),
            )
        )
    tp = sum(1 for m in matches if not m.optional)
    fp_list = [i for i in range(len(detections)) if i not in used_d]
    missed = [s.id for j, s in enumerate(truth.stalks) if required[j] and j not in used_t]
    return StalkEvaluation(
        scores=Scores.from_counts(tp, len(fp_list), len(missed)),
        matches=matches,
        false_positives=fp_list,
        missed_truth_ids=missed,
    )


class GraspEvaluation(BaseModel):
    correct: int
    wrong: int
    precision: float
    covered_truth_ids: list[int]
    coverage: float = Field(description="share of required truth stalks with a correct point")
    per_point_truth_ids: list[int | None]


def distance_to_segments(points: ArrayLike, base: ArrayLike, top: ArrayLike) -> NDArray[np.float64]:
    """(P, S) 3-D distances from each point to each segment base[s]-top[s], in metres."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(base, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(top, dtype=np.float64).reshape(-1, 3) - b
    len2 = np.maximum((d * d).sum(axis=1), 1e-18)
    rel = pts[:, None, :] - b[None, :, :]
    s = np.clip((rel * d[None]).sum(axis=2) / len2[None], 0.0, 1.0)
    closest = b[None] + s[..., None] * d[None]
    return np.linalg.norm(pts[:, None, :] - closest, axis=2)


def score_grasp_points(
    grasp_points: Sequence[GraspPoint], truth: Truth, params: MatchParams | None = None
) -> GraspEvaluation:
    """Which grasp points lie on a true stalk (within radius + margin of its axis segment)."""
    p = params or MatchParams()
    required_ids = {s.id for s in truth.stalks if s.visible_points >= truth.min_visible_points}
    if not grasp_points or not truth.stalks:
        return GraspEvaluation(
            correct=0,
            wrong=len(grasp_points),
            precision=1.0 if not grasp_points else 0.0,
            covered_truth_ids=[],
            coverage=0.0 if required_ids else 1.0,
            per_point_truth_ids=[None] * len(grasp_points),
        )
    pts = np.array([g.position for g in grasp_points])
    dist = distance_to_segments(pts, [s.base for s in truth.stalks], [s.top for s in truth.stalks])
    radius = np.array([s.radius for s in truth.stalks])
    slack = dist - (radius[None, :] + p.grasp_margin_m)
    best = np.argmin(slack, axis=1)
    hit = slack[np.arange(len(pts)), best] <= 0.0
    ids: list[int | None] = [
        truth.stalks[b].id if h else None for b, h in zip(best, hit, strict=True)
    ]
    covered = sorted({i for i in ids if i is not None and i in required_ids})
    correct = int(hit.sum())
    return GraspEvaluation(
        correct=correct,
        wrong=len(pts) - correct,
        precision=correct / len(pts),
        covered_truth_ids=covered,
        coverage=len(covered) / len(required_ids) if required_ids else 1.0,
        per_point_truth_ids=ids,
    )


def evaluate_result(
    stalks: Sequence[Stalk],
    grasp_points: Sequence[GraspPoint],
    truth: Truth,
    params: MatchParams | None = None,
) -> dict[str, Any]:
    """Everything ``stalkbot evaluate`` prints, as plain data."""
    out: dict[str, Any] = {}
    ev = match_stalks(stalks, truth, params)
    out["stalks"] = ev.model_dump()
    if grasp_points:
        out["grasp_points"] = score_grasp_points(grasp_points, truth, params).model_dump()
    return out
