"""Split a slice region that holds several stalks by the axes its points' normals vote for.

Stalks in a clump stand 0-4 cm apart at 2-3.5 cm diameters: their 1 cm histogram footprints
touch, so a slice has one region for two or three stalks, and the density peaks of
:func:`pipeline.stalks.slices.split_regions` do not part them either (the smoothed density of
two touching front arcs has one broad maximum). The points themselves do part them. The
camera sees the front arc of each stalk, and every point's normal points away from its
stalk's axis, so ``p - r n`` (horizontally, with ``r`` a typical stalk radius) lands near that
axis: the points of one stalk vote for one spot, those of two stalks for two spots a stalk
diameter apart, whatever their arcs' density. A region wider than one stalk's footprint is
split when its votes form two or three modes at least ``min_separation_m`` apart, each with a
fair share of them; each part's centroid is its points' mean (on the visible surface, like
the others). Not in the thesis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.stalks.params import CircleSplitParams


@dataclass(frozen=True, eq=False)
class SplitResult:
    """New centroids (xy) and the point labels after splitting.

    Attributes:
        centroids_xy: (K', 2) one per region, the first K the input regions' (unchanged
            unless split: a split region's first part keeps its number).
        point_region: (M,) region number 1..K' of each point, 0 if in none.
        n_split: how many regions were split.
    """

    centroids_xy: NDArray[np.float64]
    point_region: NDArray[np.int32]
    n_split: int


def vote_peaks(
    votes: NDArray[np.float64], weights: NDArray[np.float64], region: NDArray[np.int32],
    p: CircleSplitParams,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int32]]:  # fmt: skip
    """Local maxima of the smoothed, weighted 2-D histogram of all ``votes`` of a slice (one
    grid for every region: no per-region filtering), as (positions (P, 2), strengths (P,),
    the region each lies in (P,)); a maximum filter of half-width ``min_separation_m / 2``."""
    lo = votes.min(axis=0) - 3 * p.grid_m
    ij = np.floor((votes - lo) / p.grid_m).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 4, int(ij[:, 1].max()) + 4)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    h = np.bincount(flat, weights=weights, minlength=shape[0] * shape[1]).reshape(shape)
    if p.sigma_m > 0:
        h = ndimage.gaussian_filter(h, p.sigma_m / p.grid_m, truncate=3.0)
    size = 2 * max(1, round(0.5 * p.min_separation_m / p.grid_m)) + 1
    pk = np.argwhere((h == ndimage.maximum_filter(h, size=size)) & (h > 0))
    owner = np.zeros(shape, dtype=np.int32)
    owner[ij[:, 0], ij[:, 1]] = region
    # A smoothed peak may sit on an empty bin: it lies in the region of a vote beside it.
    best = np.zeros(len(pk), dtype=np.int32)
    for di, dj in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)):
        o = owner[pk[:, 0] + di, pk[:, 1] + dj]
        best = np.where(best > 0, best, o)
    keep = best > 0
    pk = pk[keep]
    return lo + (pk + 0.5) * p.grid_m, h[pk[:, 0], pk[:, 1]], best[keep]


def _strong_modes(
    cand: NDArray[np.float64], strength: NDArray[np.float64], votes: NDArray[np.float64],
    w: NDArray[np.float64], p: CircleSplitParams,
) -> NDArray[np.float64]:  # fmt: skip
    """A region's vote peaks kept as modes: strongest first, each ``min_separation_m`` from
    a stronger one, at most ``max_parts``, each the nearest mode of a ``min_share`` of the
    region's vote weight and of ``min_points`` votes, within ``max_mode_spread_m`` rms of it
    (a leaf's parallel normals smear its votes); weak ones dropped, the rest recounted."""
    ranked = cand[np.argsort(-strength, kind="stable")]
    near = np.linalg.norm(ranked[:, None] - ranked[None], axis=2) < p.min_separation_m
    kept = np.zeros(len(ranked), dtype=bool)
    for i in range(len(ranked)):
        kept[i] = not (near[i] & kept).any()
    modes = ranked[kept][: p.max_parts + 1]
    while len(modes) >= 2:
        d = np.linalg.norm(votes[:, None, :] - modes[None], axis=2)
        part = np.argmin(d, axis=1)
        wsum = np.bincount(part, weights=w, minlength=len(modes))
        share = wsum / max(w.sum(), 1e-12)
        count = np.bincount(part, minlength=len(modes))
        d2 = np.bincount(part, weights=w * d[np.arange(len(part)), part] ** 2,
                         minlength=len(modes))  # fmt: skip
        spread = np.sqrt(d2 / np.maximum(wsum, 1e-12))
        weak = (share < p.min_share) | (count < p.min_points) | (spread > p.max_mode_spread_m)
        if not weak.any():
            break
        modes = modes[~weak] if (~weak).any() else modes[:1]
    return modes[: p.max_parts]


def split_point_regions(
    xy: NDArray[np.float64],
    normals: NDArray[np.float64],
    weights: NDArray[np.float64],
    point_region: NDArray[np.int32],
    centroids_xy: NDArray[np.float64],
    p: CircleSplitParams,
) -> SplitResult:
    """Split the regions whose points' normal votes form several modes (module docstring).

    ``xy`` (M, 2), ``normals`` (M, 3) and ``weights`` (M,) are a slice's points,
    ``point_region`` (M,) their region (1..K, 0: none) and ``centroids_xy`` (K, 2) the
    regions' centroids."""
    k = len(centroids_xy)
    lab = point_region.astype(np.int32).copy()
    cents = [c for c in np.asarray(centroids_xy, dtype=np.float64).reshape(-1, 2)]
    if k == 0 or not len(xy):
        return SplitResult(np.asarray(centroids_xy).reshape(-1, 2), lab, 0)
    # numpy's stable sort of 16-bit integers is a radix sort: several times faster
    order = np.argsort(lab.astype(np.uint16) if k < 2**16 else lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(1, k + 2))
    nh = np.linalg.norm(normals[:, :2], axis=1)
    voting = (np.abs(normals[:, 2]) < p.max_normal_z) & (nh > 1e-6) & (lab > 0)
    votes_all = xy - p.vote_radius_m * normals[:, :2] / np.where(nh > 1e-6, nh, 1.0)[:, None]
    # Per region, from sums (no loop): the points' extent and the spread of the votes along
    # their major axis; one stalk's votes gather within a few millimetres of its axis.
    lv = lab[voting]
    vv = votes_all[voting]
    cnt = np.bincount(lv, minlength=k + 1).astype(np.float64)
    safe = np.maximum(cnt, 1.0)
    m = np.stack([np.bincount(lv, weights=vv[:, j], minlength=k + 1) for j in (0, 1)], 1)
    m /= safe[:, None]
    sxx, syy, sxy = (np.bincount(lv, weights=a, minlength=k + 1) / safe
                     for a in (vv[:, 0] ** 2, vv[:, 1] ** 2, vv[:, 0] * vv[:, 1]))  # fmt: skip
    cxx, cyy, cxy = sxx - m[:, 0] ** 2, syy - m[:, 1] ** 2, sxy - m[:, 0] * m[:, 1]
    major = np.sqrt(np.maximum(0.5 * (cxx + cyy) + np.hypot(0.5 * (cxx - cyy), cxy), 0.0))
    first = bounds[:-1]
    has = bounds[1:] > first
    ext = np.zeros(k + 1)
    if has.any():
        xs = xy[order]
        starts = first[has]
        span = np.maximum.reduceat(xs, starts, axis=0) - np.minimum.reduceat(xs, starts, axis=0)
        ext[1:][has] = np.linalg.norm(span, axis=1)
    tried = (
        (ext >= p.min_extent_m)
        & (ext <= p.max_extent_m)
        & (cnt >= 2 * p.min_points)
        & (major >= p.min_vote_spread_m)
    )
    tried[0] = False
    n_split = 0
    sel = voting & tried[lab]
    if not sel.any():
        return SplitResult(np.array(cents).reshape(-1, 2), lab, 0)
    pos, strength, owner = vote_peaks(votes_all[sel], weights[sel], lab[sel], p)
    n_peaks = np.bincount(owner, minlength=k + 1)
    for r in np.flatnonzero(n_peaks >= 2):
        idx = order[bounds[r - 1] : bounds[r]]
        idx = idx[voting[idx]]
        votes = votes_all[idx]
        mine = owner == r
        modes = _strong_modes(pos[mine], strength[mine], votes, weights[idx], p)
        if len(modes) < 2:
            continue
        # A voting point goes to the mode its vote is nearest; any other point of the
        # region to the axis it lies nearest a stalk radius from.
        all_idx = order[bounds[r - 1] : bounds[r]]  # ascending: the sort is stable
        ring = np.linalg.norm(xy[all_idx, None, :] - modes[None], axis=2) - p.vote_radius_m
        part_all = np.argmin(np.abs(ring), axis=1)
        d_v = np.linalg.norm(votes[:, None, :] - modes[None], axis=2)
        part_all[np.searchsorted(all_idx, idx)] = np.argmin(d_v, axis=1)
        ids = [r, *range(len(cents) + 1, len(cents) + len(modes))]
        for j, rid in enumerate(ids):
            members = all_idx[part_all == j]
            wm = weights[members]
            c = (wm[:, None] * xy[members]).sum(axis=0) / max(wm.sum(), 1e-12)
            if rid == r:
                cents[r - 1] = c
            else:
                cents.append(c)
            lab[members] = rid
        n_split += 1
    return SplitResult(np.array(cents).reshape(-1, 2), lab, n_split)
