"""Pipeline B's line search: cone search and line RANSAC over slice centroids (thesis 6.1.3,
Algorithm 2 lines 14-21), and the merging of near-duplicate lines and stalks.

The method and our readings of it are described in :mod:`pipeline.stalks.detect`, whose
:class:`~pipeline.stalks.params.StalkParams` parameterise it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.results import Stalk
from pipeline.stalks.params import StalkParams


@dataclass(frozen=True, eq=False)
class StalkLine:
    """A line through slice centroids, in the levelled frame (metres).

    Attributes:
        point: a point on the line (the base centroid, or the inliers' mean when refitted).
        direction: unit direction, pointing up.
        inliers: indices of the inlier centroids, lowest first.
        ssd: sum of squared inlier distances to the line, m^2.
    """

    point: NDArray[np.float64]
    direction: NDArray[np.float64]
    inliers: NDArray[np.int64]
    ssd: float

    def at_height(self, z: float) -> NDArray[np.float64]:
        """The point of the line at height ``z``."""
        return self.point + (z - self.point[2]) / self.direction[2] * self.direction


def _line_distances(
    points: NDArray[np.float64], origin: NDArray[np.float64], directions: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(L, P) distances of ``points`` to the lines through ``origin`` along unit ``directions``."""
    rel = points - origin
    along = directions @ rel.T
    sq = (rel * rel).sum(axis=1)[None, :] - along**2
    return np.sqrt(np.maximum(sq, 0.0))


def _fit_line(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares line (mean, unit upward direction) through ``points``."""
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    d = vt[0]
    return mean, d if d[2] >= 0 else -d


def _refit(
    c: NDArray[np.float64], members: NDArray[np.int64], p: StalkParams
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Least-squares line through ``members``; with ``refit_inlier_m`` > 0, twice more through
    only the members that close to the last fit (a leaf's or a neighbour's centroid within
    ``inlier_m`` tilts the line; dropped, it stays free for another stalk)."""
    point, direction = _fit_line(c[members])
    if p.refit_inlier_m <= 0:
        return point, direction, members
    for _ in range(2):
        d = _line_distances(c[members], point, direction[None])[0]
        keep = members[d <= p.refit_inlier_m]
        if len(keep) < 3 or len(keep) == len(members):
            break
        members = keep
        point, direction = _fit_line(c[members])
    return point, direction, members


def _closest_per_slice(
    dist: NDArray[np.float64], inl: NDArray[np.bool_], slice_of: NDArray[np.int64]
) -> NDArray[np.bool_]:
    """``inl`` keeping, per line (row) and slice, only the inlier closest to the line."""
    big = np.where(inl, dist, np.inf)
    keep = np.zeros_like(inl)
    rows = np.arange(len(big))
    for sl in np.unique(slice_of):
        cols = np.flatnonzero(slice_of == sl)
        j = cols[np.argmin(big[:, cols], axis=1)]
        keep[rows, j] = np.isfinite(big[rows, j])
    return keep


@dataclass(frozen=True, eq=False)
class _Candidate:
    """The best line from one base centroid and the centroids it looked at (its cone)."""

    line: StalkLine | None
    score: float
    looked_at: NDArray[np.int64]


def _line_from_base(
    b: int, c: NDArray[np.float64], s: NDArray[np.int64], used: NDArray[np.bool_], p: StalkParams
) -> _Candidate:
    """Cone search and line RANSAC from base centroid ``b`` over the unused centroids."""
    rel = c - c[b]
    dz = rel[:, 2]
    in_cone = (dz > 1e-9) & (np.hypot(rel[:, 0], rel[:, 1]) < dz * np.tan(p.cone_angle_rad))
    cand = np.flatnonzero(in_cone & ~used)
    looked_at = np.concatenate([[b], cand])
    if len(cand) + 1 < p.min_inliers:
        return _Candidate(None, 0.0, looked_at)
    group = looked_at
    dirs = rel[cand] / np.linalg.norm(rel[cand], axis=1, keepdims=True)
    dist = _line_distances(c[group], c[b], dirs)  # (candidates, group)
    inl = dist <= p.inlier_m
    if p.one_per_slice:
        inl = _closest_per_slice(dist, inl, s[group])
    count = inl.sum(axis=1)
    ssd = np.where(inl, dist**2, 0.0).sum(axis=1)
    if p.msac:
        # Each inlier scores 1 - (d / rho)^2: a line through the centres beats one that
        # merely passes within rho of as many of them.
        best = int(np.argmax(count - ssd / p.inlier_m**2))
    else:
        best = int(np.lexsort((ssd, -count))[0])
    if count[best] < p.min_inliers:
        return _Candidate(None, 0.0, looked_at)
    members = group[inl[best]]
    members = members[np.argsort(c[members, 2], kind="stable")]
    point, direction, best_ssd = c[b], dirs[best], float(ssd[best])
    if p.refit_line:
        point, direction, members = _refit(c, members, p)
        if len(members) < p.min_inliers:
            return _Candidate(None, 0.0, looked_at)
        best_ssd = float((_line_distances(c[members], point, direction[None])[0] ** 2).sum())
    line = StalkLine(point, direction, members, best_ssd)
    return _Candidate(line, len(members) - best_ssd / p.inlier_m**2, looked_at)


def find_stalk_lines(
    centroids: ArrayLike, slice_index: ArrayLike, params: StalkParams | None = None
) -> list[StalkLine]:
    """Cone search and line RANSAC over slice centroids (Algorithm 2 lines 14-21).

    ``centroids`` (K, 3) in the levelled frame, ``slice_index`` (K,) the slice of each.
    As published, bases are taken bottom-up and each keeps its best line. With
    ``best_first``, every base's best line is found and the best of all is accepted first
    (most inliers, MSAC-scored), the bases whose cones lost centroids to it are searched again,
    and so on: in a clump of stalks a line from the first base reached can borrow the upper
    centroids of a neighbour and leave that neighbour too few.
    """
    if params is None:
        params = StalkParams()
    p = params
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(slice_index, dtype=np.int64).reshape(-1)
    used = np.zeros(len(c), dtype=bool)
    lines: list[StalkLine] = []
    # Bases bottom-up so a stalk is found from its lowest centroid first.
    bases = np.flatnonzero(s < p.base_slices)
    bases = bases[np.lexsort((c[bases, 1], c[bases, 0], s[bases]))]
    if not p.best_first:
        for b in bases:
            if used[b]:
                continue
            line = _line_from_base(int(b), c, s, used, p).line
            if line is not None:
                used[line.inliers] = True
                lines.append(line)
        return lines
    cands = {int(b): _line_from_base(int(b), c, s, used, p) for b in bases}
    if not cands:
        return lines
    # The bases whose cone looked at each centroid (CSR by centroid), for finding the bases
    # a line's centroids were taken from. A cone only loses centroids as they are used, so
    # these first cones hold every later one.
    seen = np.concatenate([v.looked_at for v in cands.values()])
    by = np.repeat(np.fromiter(cands, dtype=np.int64), [len(v.looked_at) for v in cands.values()])
    order = np.argsort(seen, kind="stable")
    seen, by = seen[order], by[order]
    start = np.searchsorted(seen, np.arange(len(c) + 1))
    while True:
        live = [(k, v) for k, v in cands.items() if v.line is not None and not used[k]]
        if not live:
            return lines
        # Highest score; ties to the lower (earlier) base, as in the bottom-up order.
        b, best = max(live, key=lambda kv: kv[1].score)
        assert best.line is not None
        taken = best.line.inliers
        used[taken] = True
        lines.append(best.line)
        del cands[b]
        for k in taken:
            cands.pop(int(k), None)
        lookers = np.concatenate([by[start[j] : start[j + 1]] for j in taken])
        for k in np.unique(lookers).tolist():
            if k in cands and used[cands[k].looked_at].any():
                cands[k] = _line_from_base(k, c, s, used, p)


def short_stalk_lines(
    centroids: NDArray[np.float64],
    slice_index: NDArray[np.int64],
    lines: list[StalkLine],
    p: StalkParams,
) -> list[StalkLine]:
    """Lines of ``short_min_inliers`` or more through the centroids no line of ``lines`` took,
    from bases in any slice: stalks seen over a short stretch (hidden but for a window, maybe
    high up). Their cylinder check must be strong (:func:`fit_stalk_cylinder`)."""
    free = np.ones(len(centroids), dtype=bool)
    for line in lines:
        free[line.inliers] = False
    idx = np.flatnonzero(free)
    q = p.model_copy(update={"min_inliers": p.short_min_inliers,
                             "base_slices": p.slices.n_slices})  # fmt: skip
    found = find_stalk_lines(centroids[idx], slice_index[idx], q)
    return [StalkLine(ln.point, ln.direction, idx[ln.inliers], ln.ssd) for ln in found]


def dedupe_lines(
    lines: list[StalkLine], distance_m: float, heights: tuple[float, float]
) -> list[StalkLine]:
    """Drop lines within ``distance_m`` of a line with more inliers at both ``heights``."""
    if distance_m <= 0 or len(lines) < 2:
        return list(lines)
    order = sorted(range(len(lines)), key=lambda i: (-len(lines[i].inliers), lines[i].ssd))
    at = np.array([[lines[i].at_height(h)[:2] for h in heights] for i in order])  # (L, 2, 2)
    kept: list[int] = []
    for k in range(len(order)):
        if kept:
            gap = np.linalg.norm(at[kept] - at[k], axis=2).max(axis=1)
            if (gap < distance_m).any():
                continue
        kept.append(k)
    return [lines[order[k]] for k in kept]


def dedupe_stalks(
    stalks: list[Stalk], distance_m: float, heights: tuple[float, float]
) -> list[Stalk]:
    """Drop stalks within ``distance_m`` of a higher-scored one at both ``heights`` (two lines
    on the sides of one stalk fit the same cylinder)."""
    if len(stalks) < 2:
        return list(stalks)
    order = sorted(range(len(stalks)), key=lambda i: -stalks[i].score)
    b = np.array([stalks[i].base for i in order])
    t = np.array([stalks[i].top for i in order])
    at = np.stack([b[:, :2] + ((h - b[:, 2]) / (t[:, 2] - b[:, 2]))[:, None]
                   * (t[:, :2] - b[:, :2]) for h in heights], axis=1)  # fmt: skip
    kept: list[int] = []
    for k in range(len(order)):
        if kept and (np.linalg.norm(at[kept] - at[k], axis=2).max(axis=1) < distance_m).any():
            continue
        kept.append(k)
    return [stalks[order[k]] for k in sorted(kept)]
