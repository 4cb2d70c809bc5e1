"""The twin's three hard cases (issue 16): standing leaves, tight clumps, hidden stalks.

- **Standing leaves**: a blade standing near-vertical (within ``standing_leaf_tilt_max_rad``
  of vertical where it starts, hardly drooping) whose foot is 2-5 cm from a stalk's surface,
  at any height the cameras see: a second stalk to a detector that looks for vertical
  structure. Half of them (``standing_leaf_pale_fraction``) are as pale as a stalk (a drying
  blade, or one bleached by the flash), so no colour test tells them from one. Its foot keeps
  that gap to every other stalk too, and no part of it enters a stalk.
- **Tight clumps**: 2-3 near-parallel stalks on one root area, the clear gap between
  neighbouring surfaces 2-4 cm (drawn at the middle of the view, where detectors slice), so
  that their points nearly merge. They lean together as a single stalk leans, each tilted
  from that by at most ``clump_splay_max_rad``, and carry their own leaves.
- **Hidden stalks**: a row-0 stalk that leaf blades crossing in front of it hide from the
  cameras but for a window of its height, in :mod:`pipeline.twin.hidden_stalks`.

Each case draws only from the stream it is given (:func:`pipeline.twin.field.generate_field`
spawns one per case), so a probability at 0 changes nothing else in the field, and a case
never moves what the others drew.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.twin import labels
from pipeline.twin.organs import (
    LEAF_RGB,
    STAGE_HEIGHT_M,
    STALK_RGB,
    Organs,
    blade,
    ground_leaf,
    grow_on,
    jitter,
    leaning,
    node_positions,
    rind_strength,
)
from pipeline.twin.params import FieldParams
from pipeline.twin.specs import CameraView, ClumpSpec, Ground, LeafSpec, StalkSpec

F64 = NDArray[np.float64]

STANDING_LENGTH_M = (0.2, 0.5)
STANDING_WIDTH_M = (0.02, 0.05)
STANDING_DROOP_RAD_PER_M = (0.0, 0.6)


def unit(v: F64) -> F64:
    """``v``'s rows (or ``v``) scaled to unit length."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class StalkArrays:
    """The stalks as arrays, for clearances of many points at once."""

    def __init__(self, stalks: list[StalkSpec]) -> None:
        self.base = np.array([s.base for s in stalks]).reshape(-1, 3)
        self.axis = np.array([s.axis for s in stalks]).reshape(-1, 3)
        self.r0 = np.array([s.radius_base_m for s in stalks])
        self.taper = np.array([s.taper for s in stalks])
        self.height = np.array([s.height_m for s in stalks])

    def surface_gap(self, points: F64, skip: int | None = None) -> F64:
        """(points, stalks) horizontal distances from each point to each stalk's surface at
        the point's height (inf where the point is not beside the stalk; ``skip`` too)."""
        t = (points[:, None, 2] - self.base[None, :, 2]) / self.axis[None, :, 2]
        c = self.base[None] + t[..., None] * self.axis[None]
        d = np.linalg.norm(points[:, None, :2] - c[..., :2], axis=-1)
        r = self.r0 * (1.0 - (1.0 - self.taper) * np.clip(t, 0.0, self.height) / self.height)
        gap = np.where((t >= -0.03) & (t <= self.height), d - r, np.inf)
        if skip is not None:
            gap[:, skip] = np.inf
        return gap


def _edges(leaf: LeafSpec) -> F64:
    half = 0.5 * leaf.widths[:, None] * leaf.sides
    return np.concatenate([leaf.centers, leaf.centers + half, leaf.centers - half])


# -- tight clumps ---------------------------------------------------------------------------


def clump(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    view: CameraView,
    xy: tuple[float, float],
    ids: tuple[int, int, int],
    max_height_m: float,
    leaf_scale: float,
) -> tuple[Organs, ClumpSpec]:
    """A plant of 2-3 near-parallel stalks at ``xy`` (the first stalk's foot), each the next
    one's neighbour, their surfaces ``clump_gap_*`` apart at the middle of the view; ``ids``
    are (the first stalk's id, plant, row). Leaves, sheaths and vines as other stalks'."""
    first_id, plant, row = ids
    n = int(rng.integers(2, 4))
    # The clump leans as a single stalk does, its stalks' splay within lean_max_rad too.
    most = max(params.lean_max_rad - params.clump_splay_max_rad, 0.0)
    lean = min(abs(rng.normal(0.0, params.lean_max_rad / 2.0)), most)
    lean_az = rng.uniform(0.0, 2.0 * np.pi)
    common = leaning(lean, lean_az)
    u = unit(np.cross(common, [0.0, 1.0, 0.0]))  # along the row, across the common axis
    v = np.cross(common, u)
    g0 = float(ground.height(*xy))
    lo, hi = view.heights(xy[1])
    z_ref = g0 + max(0.1, 0.5 * float(lo + hi))
    s_ref = (z_ref - g0) / common[2]
    hmin, hmax = STAGE_HEIGHT_M[params.stage]
    heights = rng.uniform(hmin, hmax, n) * np.where(np.arange(n) > 0, 0.85, 1.0)
    radii = 0.5 * rng.uniform(*params.diameter_range_m(), n)
    r_ref = radii * (1.0 - (1.0 - params.taper) * np.minimum(s_ref, heights) / heights)
    points = [np.array([xy[0], xy[1], g0]) + s_ref * common]
    for k in range(1, n):
        d = r_ref[k - 1] + r_ref[k] + rng.uniform(params.clump_gap_min_m, params.clump_gap_max_m)
        q = points[-1] + d * u  # fallback: along the row
        for _ in range(24):
            phi = rng.uniform(0.0, 2.0 * np.pi)
            c = points[-1] + d * (np.cos(phi) * u + np.sin(phi) * v)
            apart = all(
                np.linalg.norm(c - points[j]) >= r_ref[j] + r_ref[k] + params.clump_gap_min_m
                for j in range(k - 1)
            )
            if apart and abs(c[1] - xy[1]) <= 0.08:  # the row stays a row
                q = c
                break
        points.append(q)
    out = Organs()
    for k, p in enumerate(points):
        splay = rng.uniform(0.0, min(params.clump_splay_max_rad, params.lean_max_rad))
        psi = rng.uniform(0.0, 2.0 * np.pi)
        axis = unit(common + np.tan(splay) * (np.cos(psi) * u + np.sin(psi) * v))
        t = (p[2] - g0) / axis[2]
        for _ in range(4):  # slide down the axis onto the ground
            b = p - t * axis
            t = (p[2] - float(ground.height(b[0], b[1]))) / axis[2]
        base = p - t * axis
        base[2] = float(ground.height(base[0], base[1]))
        spec = StalkSpec(
            id=first_id + k,
            plant=plant,
            row=row,
            base=base,
            axis=axis,
            height_m=float(heights[k]),
            radius_base_m=float(radii[k]),
            taper=params.taper,
            nodes_m=node_positions(params, rng, float(heights[k])),
            rind_strength_n=rind_strength(params, rng),
            tint=jitter(rng, STALK_RGB, 0.06),
        )
        out.stalks.append(spec)
        grow_on(out, params, rng, rng, ground, spec, max_height_m, leaf_scale)
    if rng.random() < params.vertical_leaf_probability:
        out.leaves.append(ground_leaf(params, rng, ground, out.stalks[-1]))
    return out, ClumpSpec(tuple(s.id for s in out.stalks), z_ref)


# -- standing leaves ------------------------------------------------------------------------


def standing_leaves(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    view: CameraView,
    stalks: list[StalkSpec],
) -> list[LeafSpec]:
    """For each plant with ``standing_leaf_probability``, a standing blade beside one of its
    stalks (none if 20 tries find no place clear of the stalks)."""
    plants: dict[int, list[int]] = {}
    for i, s in enumerate(stalks):
        plants.setdefault(s.plant, []).append(i)
    arrays = StalkArrays(stalks)
    out = []
    for members in plants.values():
        if rng.random() >= params.standing_leaf_probability:
            continue
        i = members[int(rng.integers(len(members)))]
        leaf = _standing_leaf(params, rng, ground, view, stalks[i], i, arrays)
        if leaf is not None:
            out.append(leaf)
    return out


def _standing_leaf(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    view: CameraView,
    s: StalkSpec,
    index: int,
    arrays: StalkArrays,
) -> LeafSpec | None:
    top = min(float(view.heights(s.base[1])[1]), s.height_m * s.axis[2])
    top = max(top, 0.05)
    pale = rng.random() < params.standing_leaf_pale_fraction
    for _ in range(20):
        z = s.base[2] + rng.uniform(0.03, top)
        t = (z - s.base[2]) / s.axis[2]
        gap = rng.uniform(params.standing_leaf_gap_min_m, params.standing_leaf_gap_max_m)
        az = rng.uniform(0.0, 2.0 * np.pi)
        attach = (
            s.base
            + t * s.axis
            + (float(s.radius_at(t)) + gap) * np.array([np.cos(az), np.sin(az), 0.0])
        )
        leaf = blade(
            rng,
            ground,
            attach,
            az + rng.uniform(-0.6, 0.6),  # roughly away from the stalk
            rng.uniform(*STANDING_LENGTH_M),
            rng.uniform(*STANDING_WIDTH_M),
            rng.uniform(np.pi / 2 - params.standing_leaf_tilt_max_rad, np.pi / 2 - 0.02),
            rng.uniform(*STANDING_DROOP_RAD_PER_M),
            rng.uniform(-0.4, 0.4),
            labels.LEAF,
            jitter(rng, PALE_LEAF_RGB if pale else LEAF_RGB, 0.1),
        )
        foot_clear = arrays.surface_gap(attach[None], skip=index).min() >= (
            params.standing_leaf_gap_min_m
        )
        if foot_clear and arrays.surface_gap(_edges(leaf)).min() >= 0.003:
            return leaf
    return None


PALE_LEAF_RGB = np.array([0.62, 0.70, 0.42])
"""A drying or flash-bleached blade: red/green 0.89, like a stalk's (organs.STALK_RGB)."""
