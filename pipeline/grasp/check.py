"""The check every grasp point passes before pipeline C returns it (issue 16; not in the thesis).

A grasp point is a slice centroid that survived the brightness test and was chained with its
neighbours in the slices above and below. On scenes the twin did not make, 2.5 % of them sat
2-7 cm beside the nearest stalk, in vertical runs of two or three: a near-vertical leaf, or the
gap between two stalks of a clump. For the arm each is a wasted approach or a leaf in the
v-block, so here the stalk under each grasp point is tested before it is returned:

1. **a local cylinder**: the points within ``search_m`` across and ``half_height_m`` along
   ``up`` of the grasp point are fitted with the best stalk-sized circle across the stalk (the
   radius held in ``radius_m``, trimmed to ``inlier_m``). A stalk gives: a stalk the point lies
   in (a gap's or a leaf's points fit, if anything, the neighbour beside them, centimetres
   away); points on the side of the circle the cameras see (the flanks of two stalks round a
   gap fit a circle too, hollow towards the camera, and so do a leaf and the stalk behind
   it; when the free fit curves that way, a second fit started from a circle behind the
   surface decides, since on a thin or smeared stalk the free fit can shrink to the smallest
   radius with points all round it, unless that one is held at the largest radius, flat as a
   leaf); a low residual with most points on the circle; normals turning through
   ``min_arc_rad`` or more over the surface facing the camera (a flat leaf's all point one
   way; ``min_arc_flat_rad`` when the fit is held at the largest radius, flatter than a
   stalk); and normals whose common perpendicular, the axis, is near ``up``;
2. **agreement between slices**: a grasp point's axis must agree with the nearest checked
   point of its stalk in another slice (when it has one; and their radii too, when
   ``max_radius_ratio`` is set): a point far off the rest of its chain is a leaf or a
   neighbour linked to it;
3. **colour**: the mean colour of its points must be a stalk's (red at least
   ``min_red_green_ratio`` times green); a cloud without colour skips this test with a warning.

Every criterion gives a score in [0, 1] (1 comfortably inside its bound, 0.5 at the bound) and
the grasp point's ``confidence`` is their geometric mean; a point failing any bound, or whose
check cannot run (fewer than ``min_points`` near it), is dropped with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.cloud import PointCloud
from pipeline.grasp.params import GraspCheckParams

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class LocalFit:
    """A circle across the stalk at one grasp point, in levelled coordinates (metres)."""

    center: F64  # (2,) axis position across
    radius_m: float
    residual_m: float
    inlier_fraction: float
    arc_rad: float
    tilt_rad: float
    points: int
    red_green: float | None
    front_fraction: float = 1.0  # of the inliers, on the side of the circle facing a camera


@dataclass(frozen=True)
class CheckOutcome:
    """Per grasp point: confidence in [0, 1], the reason it was dropped (None: kept), the
    local fit and each criterion's score; and what the check skipped (``warnings``)."""

    confidence: NDArray[np.float64]
    reasons: list[str | None]
    warnings: list[str]
    fits: list[LocalFit | None]
    scores: list[dict[str, float]]

    @property
    def keep(self) -> NDArray[np.bool_]:
        return np.array([r is None for r in self.reasons], dtype=bool)


def _score(value: float, bound: float, *, upper: bool = True) -> float:
    """1 at the best end, 0.5 at the bound, 0 past it (``upper``: value must be <= bound)."""
    if upper:
        margin = 1.0 - value / bound if bound > 0 else 0.0
    else:
        margin = value / bound - 1.0 if bound > 0 else 1.0
    if margin < 0.0:
        return 0.0
    return 0.5 + 0.5 * min(1.0, margin)


def _circle(
    p: F64, radius_m: tuple[float, float], start: tuple[F64, float] | None = None
) -> tuple[F64, float]:
    """The stalk-sized circle through 2-D points: Kasa's algebraic fit (or ``start``: centre
    and radius), then Gauss-Newton on the geometric distances (the algebraic fit shrinks
    circles seen over a short arc); a radius outside ``radius_m`` is held at the nearer bound
    and only the centre refitted, so a flat leaf or a tight blob is judged as the best stalk it
    could be."""
    if start is not None:
        c, r = np.array(start[0], dtype=np.float64), float(start[1])
    else:
        a = np.column_stack([p, np.ones(len(p))])
        try:
            d, e, f = np.linalg.solve(a.T @ a, a.T @ -(p**2).sum(axis=1))
        except np.linalg.LinAlgError:
            return p.mean(axis=0), radius_m[0]
        c = np.array([-d / 2.0, -e / 2.0])
        r = math.sqrt(max(float(c @ c - f), 0.0))
        if not math.isfinite(r) or np.linalg.norm(c - p.mean(axis=0)) > 10 * radius_m[1]:
            c, r = p.mean(axis=0), radius_m[1]  # nearly collinear: start from a flat-leaf guess
    fixed = False
    for _ in range(6):
        if not radius_m[0] <= r <= radius_m[1]:
            r, fixed = min(max(r, radius_m[0]), radius_m[1]), True
        v = p - c
        dist = np.maximum(np.sqrt((v * v).sum(axis=1)), 1e-9)
        jac = np.column_stack([-v / dist[:, None], -np.ones(len(p))])
        if fixed:
            jac = jac[:, :2]
        try:
            step = np.linalg.solve(jac.T @ jac, jac.T @ (r - dist))
        except np.linalg.LinAlgError:
            break
        c = c + step[:2]
        if not fixed:
            r += float(step[2])
        if np.abs(step).max() < 1e-5:
            break
    return c, abs(r)


def _arc_span(directions: F64) -> float:
    """The angle (rad) the middle 90 % of unit 2-D ``directions`` spread over around their mean:
    a stalk's normals turn with its surface, a flat leaf's all point one way."""
    if len(directions) < 2:
        return 0.0
    mean = directions.mean(axis=0)
    ref = math.atan2(mean[1], mean[0])
    dev = np.angle(np.exp(1j * (np.arctan2(directions[:, 1], directions[:, 0]) - ref)))
    lo, hi = np.percentile(dev, [5.0, 95.0])
    return float(hi - lo)


def _behind(p: F64, views: F64, radius_m: tuple[float, float]) -> tuple[F64, float]:
    """A start for a circle behind the points as the nearest camera sees them: a radius of half
    their width across its line of sight, the centre that far behind their middle."""
    mid = np.median(p, axis=0)
    towards = views[np.argmin(np.linalg.norm(views - mid, axis=1))] - mid
    towards /= max(float(np.linalg.norm(towards)), 1e-12)
    across = (p - mid) @ np.array([-towards[1], towards[0]])
    lo, hi = np.percentile(across, [5.0, 95.0])
    r = min(max(0.5 * float(hi - lo), radius_m[0]), radius_m[1])
    return mid - r * towards, r


def fit_local(
    xyz: F64,
    normals: F64,
    rgb: NDArray[np.uint8] | None,
    params: GraspCheckParams,
    viewpoints: F64 | None = None,
    *,
    behind: bool = False,
) -> LocalFit | None:
    """The circle of a grasp point's neighbours across the stalk (levelled: +z is up), or None
    when there are too few to fit one. Normals only judge the fit: they face the first camera,
    so on a stalk seen from several frames half the arc's normals may point inwards.
    ``viewpoints`` (levelled, (K, 3); default the origin) are where the surface was seen from.
    ``behind`` starts the fit from a circle behind the points as the cameras see them
    (:func:`_behind`) instead of the algebraic fit: on a noisy arc the free fit can curve the
    wrong way, a circle hollow towards the camera, or shrink to the smallest radius with the
    points all round it."""
    if len(xyz) < 3:
        return None
    p = xyz[:, :2]
    v = np.zeros((1, 2)) if viewpoints is None else np.asarray(viewpoints, np.float64)[:, :2]
    inl = np.ones(len(p), dtype=bool)
    center, r = np.zeros(2), 0.0
    start = _behind(p, v, params.radius_m) if behind else None
    # Trim: a leaf or a neighbour's arc pulls the first fit, whose inliers are then one arc.
    for _ in range(4):
        if inl.sum() < 3:
            break
        center, r = _circle(p[inl], params.radius_m, start)
        if start is not None:
            start = (center, r)
        new = np.abs(np.linalg.norm(p - center, axis=1) - r) <= params.inlier_m
        if np.array_equal(new, inl):
            break
        inl = new
    resid = np.abs(np.linalg.norm(p - center, axis=1) - r)
    inl = resid <= params.inlier_m
    if inl.sum() < 3:
        return LocalFit(center, r, math.inf, 0.0, 0.0, math.pi / 2, len(xyz), None)
    radial = p[inl] - center
    radial /= np.maximum(np.linalg.norm(radial, axis=1), 1e-12)[:, None]
    flat_n = normals[inl, :2]
    sign = np.where((flat_n * radial).sum(axis=1) < 0.0, -1.0, 1.0)
    length = np.linalg.norm(flat_n, axis=1)
    across = length > 0.5
    arc = _arc_span(sign[across, None] * flat_n[across] / length[across, None])
    # The axis is the direction every inlier normal is perpendicular to.
    ni = normals[inl]
    _, vecs = np.linalg.eigh(ni.T @ ni)
    tilt = math.acos(min(1.0, abs(float(vecs[2, 0]))))
    rg = None
    if rgb is not None:
        c = rgb[inl].astype(np.float64).mean(axis=0)
        rg = float(c[0] / max(c[1], 1e-6))
    towards = v - center
    towards /= np.maximum(np.linalg.norm(towards, axis=1), 1e-12)[:, None]
    seen = (radial @ towards.T).max(axis=1) >= math.cos(params.front_max_rad)
    front = float(np.mean(seen))
    return LocalFit(
        front_fraction=front,
        center=center,
        radius_m=r,
        residual_m=float(np.sqrt(np.mean(resid[inl] ** 2))),
        inlier_fraction=float(inl.sum() / len(xyz)),
        arc_rad=arc,
        tilt_rad=tilt,
        points=len(xyz),
        red_green=rg,
    )


def _flat(f: LocalFit, params: GraspCheckParams) -> bool:
    """Whether the fit is held at the largest stalk radius: its points are flatter than any
    stalk (a leaf's face, unless its normals clearly turn)."""
    return f.radius_m >= params.radius_m[1] * (1.0 - 1e-9)


def _fit_scores(
    f: LocalFit, grasp_xy: F64, params: GraspCheckParams
) -> tuple[dict[str, float], str | None]:
    """Each criterion's score and the first failed one's reason."""
    lo, hi = params.radius_m
    r = f.radius_m
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    outside = max(0.0, float(np.linalg.norm(f.center - grasp_xy)) - r)
    flat = _flat(f, params)
    min_arc = max(params.min_arc_rad, params.min_arc_flat_rad) if flat else params.min_arc_rad
    # The fit holds the radius in range: at a bound it scores 0.5 and the residual decides.
    scores = {
        "radius": max(0.5, _score(abs(r - mid), half)),
        "inside": _score(outside, params.max_outside_m),
        "residual": _score(f.residual_m, params.max_residual_m),
        "inliers": _score(f.inlier_fraction, params.min_inlier_fraction, upper=False),
        "arc": _score(f.arc_rad, min_arc, upper=False),
        "tilt": _score(f.tilt_rad, params.max_tilt_rad),
        "front": _score(f.front_fraction, params.min_front_fraction, upper=False),
    }
    reasons = {
        "inside": f"it lies {100 * outside:.1f} cm outside the nearest stalk surface (a leaf or "
        "the gap beside a stalk)",
        "residual": f"the points near it fit no cylinder (residual {1000 * f.residual_m:.1f} mm)",
        "inliers": f"only {100 * f.inlier_fraction:.0f} % of the points near it lie on one "
        "cylinder",
        "arc": f"its surface covers only {math.degrees(f.arc_rad):.0f} degrees of arc"
        + (", flatter than a stalk" if flat else "")
        + " (flat: a leaf)",
        "tilt": f"the local axis leans {f.tilt_rad:.2f} rad from vertical",
        "front": f"{100 * (1 - f.front_fraction):.0f} % of the circle's points lie on a side no "
        "camera sees (the gap between two stalks, or a leaf before "
        "a stalk)",
    }
    failed = next((k for k, v in scores.items() if v == 0.0), None)
    return scores, None if failed is None else reasons[failed]


def _agreement(
    axes: F64,
    radii: F64,
    groups: NDArray[np.int64],
    slices: NDArray[np.int64],
    ok: NDArray[np.bool_],
    i: int,
    params: GraspCheckParams,
) -> tuple[float, float] | None:
    """Grasp point ``i``'s agreement with the nearest checked point of its stalk in another
    slice: the horizontal offset between their fitted axes beyond what the stalk's lean allows
    (m) and the ratio of their radii; None when its stalk has no other checked slice. (A
    stalk's chain can join two stalks of a clump, so a line through all of it would not do.)"""
    others = np.flatnonzero((groups == groups[i]) & ok & (slices != slices[i]))
    if len(others) == 0:
        return None
    d = np.linalg.norm(axes[others, :2] - axes[i, :2], axis=1)
    dh = np.abs(axes[others, 2] - axes[i, 2])
    excess = np.maximum(0.0, d - math.tan(params.slice_lean_rad) * dh)
    j = int(np.argmin(excess))
    r_i, r_j = radii[i], radii[others[j]]
    return float(excess[j]), max(r_i, r_j) / max(min(r_i, r_j), 1e-6)


def check_grasp_points(
    positions: F64,
    groups: NDArray[np.int64],
    slices: NDArray[np.int64],
    cloud: PointCloud,
    basis: F64,
    params: GraspCheckParams,
    viewpoints: F64 | None = None,
) -> CheckOutcome:
    """Check each grasp point against ``cloud`` (with normals; levelled by ``basis``, whose
    third row is up, as :func:`pipeline.grasp.steps.level_basis` makes it). ``groups`` is each
    point's stalk and ``slices`` the slice it came from; ``viewpoints`` ((K, 3), cloud frame,
    default its origin: the camera) are the cameras that saw the cloud. Returns the confidences, the
    reasons of the dropped ones (module docstring)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    k = len(pos)
    warnings: list[str] = []
    if cloud.normals is None:
        raise ValueError("the grasp-point check needs the cloud's normals")
    rgb = cloud.rgb
    if rgb is None and params.min_red_green_ratio is not None:
        warnings.append("the cloud has no colour: the grasp-point check skipped its colour test")
    xyz_l = cloud.xyz @ basis.T
    n_l = cloud.normals @ basis.T
    pos_l = pos @ basis.T
    views = np.zeros((1, 3)) if viewpoints is None else np.asarray(viewpoints, np.float64)
    view_l = views.reshape(-1, 3) @ basis.T
    reasons: list[str | None] = [None] * k
    scores: list[dict[str, float]] = [{} for _ in range(k)]
    fits: list[LocalFit | None] = [None] * k
    reach = math.hypot(params.search_m, params.half_height_m)
    near = cKDTree(xyz_l).query_ball_point(pos_l, reach) if len(xyz_l) and k else [[]] * k
    for i in range(k):
        idx = np.asarray(near[i], dtype=np.intp)
        if len(idx):
            rel = xyz_l[idx] - pos_l[i]
            band = (np.abs(rel[:, 2]) <= params.half_height_m) & (
                np.hypot(rel[:, 0], rel[:, 1]) <= params.search_m
            )
            idx = idx[band]
        if len(idx) < params.min_points:
            reasons[i] = (
                f"too few points near it to check the stalk ({len(idx)}, the check needs "
                f"{params.min_points})"
            )
            continue
        if len(idx) > params.max_points:
            idx = idx[:: math.ceil(len(idx) / params.max_points)]
        near_rgb = None if rgb is None else rgb[idx]
        f = fit_local(xyz_l[idx], n_l[idx], near_rgb, params, view_l)
        if f is None:
            reasons[i] = "too few points near it to fit a stalk"
            continue
        scores[i], reasons[i] = _fit_scores(f, pos_l[i, :2], params)
        if scores[i]["front"] == 0.0:
            # The free fit curved away from the cameras: judge the best circle behind the
            # surface instead (a gap's points fit that no better). One held at the largest
            # radius is a flat surface, a leaf's: on the training seeds every wrong grasp
            # point this second fit let through was one, and half the right ones.
            g = fit_local(xyz_l[idx], n_l[idx], near_rgb, params, view_l, behind=True)
            if g is not None and not _flat(g, params):
                g_scores, g_reason = _fit_scores(g, pos_l[i, :2], params)
                if g_reason is None:
                    f, scores[i], reasons[i] = g, g_scores, None
        fits[i] = f
        if params.min_red_green_ratio is not None and f.red_green is not None:
            scores[i]["colour"] = _score(f.red_green, params.min_red_green_ratio, upper=False)
            if scores[i]["colour"] == 0.0 and reasons[i] is None:
                reasons[i] = (
                    f"its points are coloured like a leaf (red/green {f.red_green:.2f}, a stalk "
                    f"has at least {params.min_red_green_ratio})"
                )
    axis_l = pos_l.copy()
    radii = np.full(k, np.nan)
    for i, f in enumerate(fits):
        if f is not None:
            axis_l[i, :2] = f.center
            radii[i] = abs(f.radius_m)
    geometric_ok = np.array([r is None for r in reasons], dtype=bool)
    for i in np.flatnonzero(geometric_ok):
        agree = _agreement(axis_l, radii, groups, slices, geometric_ok, int(i), params)
        if agree is None:
            continue
        offset, ratio = agree
        limit = params.max_radius_ratio
        radius_score = 1.0 if limit is None or limit <= 1.0 else _score(ratio - 1.0, limit - 1.0)
        scores[i]["slices"] = min(_score(offset, params.max_slice_offset_m), radius_score)
        if scores[i]["slices"] == 0.0:
            reasons[i] = (
                f"it disagrees with the next slice of its stalk ({100 * offset:.1f} cm off its "
                f"axis, radius {ratio:.1f} times its)"
            )
    conf = np.zeros(k)
    for i in range(k):
        if scores[i]:
            vals = np.array(list(scores[i].values()))
            conf[i] = 0.0 if (vals == 0).any() else float(np.exp(np.log(vals).mean()))
        if reasons[i] is None and conf[i] < params.min_confidence:
            reasons[i] = f"its confidence {conf[i]:.2f} is below {params.min_confidence}"
    return CheckOutcome(conf, reasons, warnings, fits, scores)
