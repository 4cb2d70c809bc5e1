"""Ground levelling (thesis 6.1.2): RANSAC plane on the brown points, then rotate the cloud so the
ground is horizontal at z = 0 with +z up.

The thesis notes that about 70 % of the brown pixels are ground (the rest dead leaves), so a plane
fitted to brown points by RANSAC is the ground. If too few brown points exist, all points are
used. Plane hypotheses more than ``max_tilt_rad`` from ``up_hint`` are rejected: a row of
plants is itself close to a (vertical) plane, and dead leaves are brown too. The default hint
is the camera's up, -y in OpenCV camera axes, since stereo clouds (and clouds stitched into the
first camera's frame) come in that frame; give (0, 0, 1) for a world-frame cloud, or None to
allow any orientation. "Up" is the hint's side of the plane; without a hint, the side the
camera is on (a camera sees the ground from above), or when the camera lies on the plane, the
side holding most of the off-plane points (the plants). The transform is the smallest
rotation taking the ground normal to +z followed by a shift putting the plane at z = 0, so the
heading of the input frame is kept.

Limits: the method assumes a roughly planar ground. A rough, ridged soil has no single plane;
the one found (see :class:`LevelParams` for the refit that makes it the soil's mean plane)
is measured against the soil's area-weighted plane, :func:`surface_tilt_rad`. On planar soil
the tilt left is a few hundredths of a degree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.frontend.filters import voxel_downsample
from pipeline.frontend.normals import estimate_normals


class LevelParams(BaseModel):
    """Ground plane RANSAC and the "brown" colour rule.

    The thesis gives neither a distance threshold nor a brown definition; ours: inliers within
    2 cm, 500 hypotheses scored on a 5,000-point sample, then a least-squares refit (below).
    Brown = hue 10-50 degrees, saturation 0.15-0.85, value 0.02-0.85 (HSV; soil under a flash
    at a grazing angle is very dark). Refused unless at least ``min_inlier_fraction`` of the
    points used lie on the plane. ``up_hint`` / ``max_tilt_rad``: see the module docstring (the
    flash camera of chapter 6 is pitched up 0.25 rad and fields tilt a few degrees, so 0.6 rad
    leaves room). With a hint, a plane also loses ``below_weight`` times the share of all points
    more than ``below_margin_m`` under it, so a slanted sheet of dead leaves (brown, and in
    the twin more of them than soil) does not win over the ground beneath it.

    The points used are thinned to one per ``voxel_m`` cube and given normals over
    ``normal_radius_m``; an inlier must also have its normal within ``max_normal_angle_rad`` of
    the plane's (as PCL's normal-plane model; None: distance only). That keeps dead leaves
    that a candidate plane merely cuts through from counting: on twin flash frames with rough,
    ridged soil the residual tilt drops several-fold.

    The plane is then refitted by least squares to every point from ``refit_below_m`` under it
    to ``refit_above_m`` over it, the band above capped at ``refit_above_sigmas`` robust
    standard deviations of the points' offsets, until it settles (at most ``refit_iterations``
    times; without an up hint "under" is unknown and both sides get the capped band). The band
    spans a tilled soil's furrows and ridges; the cap keeps dead leaves lying on smooth soil
    out. Against a refit on the RANSAC inliers only, it leaves several times less tilt in the
    soil (:func:`surface_tilt_rad`) on twin flash frames of rough, ridged soil, on the seeds it
    was chosen on (0-23) and on held-out seeds and soil variants alike, and no more on
    near-flat soil (``stalkbot bench frontend --level-frames N`` measures it).
    """

    model_config = ConfigDict(extra="forbid")

    distance_threshold_m: float = Field(0.02, gt=0.0)
    iterations: int = Field(500, ge=1, le=100_000)
    sample_points: int = Field(5_000, ge=100)
    hue_min_deg: float = Field(10.0, ge=0.0, le=360.0)
    hue_max_deg: float = Field(50.0, ge=0.0, le=360.0)
    sat_min: float = Field(0.15, ge=0.0, le=1.0)
    sat_max: float = Field(0.85, ge=0.0, le=1.0)
    val_min: float = Field(0.02, ge=0.0, le=1.0)
    val_max: float = Field(0.85, ge=0.0, le=1.0)
    min_brown_points: int = Field(500, ge=3)
    min_inlier_fraction: float = Field(0.03, gt=0.0, le=1.0)
    up_hint: tuple[float, float, float] | None = (0.0, -1.0, 0.0)
    max_tilt_rad: float = Field(0.6, gt=0.0, le=np.pi / 2)
    below_weight: float = Field(1.0, ge=0.0)
    below_margin_m: float = Field(0.05, gt=0.0)
    voxel_m: float = Field(0.01, gt=0.0)
    normal_radius_m: float = Field(0.03, gt=0.0)
    max_normal_angle_rad: float | None = Field(0.45, gt=0.0, le=np.pi / 2)
    refit_below_m: float = Field(0.10, ge=0.0)
    refit_above_m: float = Field(0.05, gt=0.0)
    refit_above_sigmas: float = Field(3.0, gt=0.0)
    refit_iterations: int = Field(10, ge=0, le=100)
    seed: int = 0

    @model_validator(mode="after")
    def _check(self) -> LevelParams:
        for lo, hi in (("hue_min_deg", "hue_max_deg"), ("sat_min", "sat_max"),
                       ("val_min", "val_max")):  # fmt: skip
            if getattr(self, lo) >= getattr(self, hi):
                raise ValueError(f"{lo} must be below {hi}")
        if self.up_hint is not None and not np.linalg.norm(self.up_hint) > 0:
            raise ValueError("up_hint must be a non-zero vector (or None)")
        return self


class LevelResult(BaseModel):
    """The levelled cloud, the 4x4 transform applied (T_level_input), the plane found, and
    its inlier count among the thinned points used for the fit."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    cloud: PointCloud
    transform: list[list[float]]
    plane: list[float]  # a, b, c, d of the ground in the input frame, unit normal pointing up
    inliers: int
    used_brown: bool

    def transform_array(self) -> NDArray[np.float64]:
        return np.asarray(self.transform, dtype=np.float64)


def brown_mask(rgb: NDArray[np.uint8], params: LevelParams) -> NDArray[np.bool_]:
    """Points whose colour counts as brown (soil, dead leaves) under ``params``."""
    c = rgb.astype(np.float64) / 255.0
    mx, mn = c.max(axis=1), c.min(axis=1)
    span = mx - mn
    safe = np.where(span > 0, span, 1.0)
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    hue = (
        np.where(
            mx == r,
            ((g - b) / safe) % 6.0,
            np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
        )
        * 60.0
    )
    sat = np.where(mx > 0, span / np.where(mx > 0, mx, 1.0), 0.0)
    return (
        (span > 0)
        & (hue >= params.hue_min_deg) & (hue <= params.hue_max_deg)
        & (sat >= params.sat_min) & (sat <= params.sat_max)
        & (mx >= params.val_min) & (mx <= params.val_max)
    )  # fmt: skip


def fit_plane_ransac(
    xyz: NDArray[np.float64],
    params: LevelParams,
    rng: np.random.Generator,
    context: NDArray[np.float64] | None = None,
    normals: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """RANSAC plane (unit normal n, offset d with n.p + d = 0) and the inlier mask over ``xyz``.

    With ``params.up_hint`` the normal points to the hint's side, and a hypothesis loses
    ``below_weight`` times the share of ``context`` points (default ``xyz``) lying more than
    ``below_margin_m`` under it: nothing should be under the ground. With per-point
    ``normals``, inliers must also agree in orientation (``max_normal_angle_rad``).
    """
    n = len(xyz)
    if n < 3:
        raise StalkbotError(f"no ground plane: only {n} points to fit")
    cos_min = (
        None if normals is None or params.max_normal_angle_rad is None
        else float(np.cos(params.max_normal_angle_rad))
    )  # fmt: skip
    pick = np.arange(n) if n <= params.sample_points else rng.choice(n, params.sample_points, False)
    sample = xyz[pick]
    sample_n = None if cos_min is None else normals[pick]  # type: ignore[index]
    tri = sample[rng.integers(0, len(sample), size=(params.iterations, 3))]
    hyp = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(hyp, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        raise StalkbotError("no ground plane: the points are collinear or coincide")
    hyp = hyp[ok] / norm[ok, None]
    d = -(hyp * tri[ok, 0]).sum(axis=1)
    below_sample = None
    if params.up_hint is not None:
        hint = np.asarray(params.up_hint, dtype=np.float64)
        cos = hyp @ (hint / np.linalg.norm(hint))
        hyp, d = hyp * np.sign(cos)[:, None], d * np.sign(cos)
        upright = np.abs(cos) >= np.cos(params.max_tilt_rad)
        if not upright.any():
            raise StalkbotError(
                f"no ground plane within {np.degrees(params.max_tilt_rad):.0f} deg of the up "
                f"direction {params.up_hint}; is the cloud in the camera frame?"
            )
        hyp, d = hyp[upright], d[upright]
        ctx = xyz if context is None else context
        below_sample = (
            ctx if len(ctx) <= params.sample_points
            else ctx[rng.choice(len(ctx), params.sample_points, False)]
        )  # fmt: skip
    # Score hypotheses in chunks so memory stays bounded (hypotheses x sample distances).
    best, best_score = 0, -np.inf
    for start in range(0, len(hyp), 64):
        nrm, off = hyp[start : start + 64], d[start : start + 64]
        # einsum, not @: OpenBLAS's threaded skinny products crawl on busy cores.
        score = np.abs(np.einsum("ij,kj->ik", sample, nrm) + off) <= params.distance_threshold_m
        if sample_n is not None:
            score &= np.abs(np.einsum("ij,kj->ik", sample_n, nrm)) >= cos_min
        score = score.mean(axis=0)
        if below_sample is not None:
            under = np.einsum("ij,kj->ik", below_sample, nrm) + off
            under = (under < -params.below_margin_m).mean(axis=0)
            score = score - params.below_weight * under
        i = int(np.argmax(score))
        if score[i] > best_score:
            best, best_score = start + i, float(score[i])
    plane = np.append(hyp[best], d[best])

    def inliers(pl: NDArray[np.float64]) -> NDArray[np.bool_]:
        inl = np.abs(_dot(xyz, pl[:3]) + pl[3]) <= params.distance_threshold_m
        if cos_min is not None:
            inl &= np.abs(_dot(normals, pl[:3])) >= cos_min  # type: ignore[arg-type]
        return inl

    # Least-squares refit over the whole band the ground occupies, repeated until it settles.
    # The RANSAC inliers alone are one facet of a rough, ridged soil (a 2 cm band, normals
    # agreeing) and tilt with it; the band takes in the furrows (anything below the ground is
    # soil) and the ridges, but not the dead leaves lying higher.
    hinted = params.up_hint is not None
    for _ in range(params.refit_iterations):
        off = _dot(xyz, plane[:3]) + plane[3]
        below = params.refit_below_m if hinted else params.refit_above_m
        band = (off >= -below) & (off <= params.refit_above_m)
        if band.sum() < 3:
            break
        # The soil's own spread (a robust sigma) caps the band above, so on smooth soil the
        # dead leaves lying a few centimetres up stay out of the fit.
        mad = float(np.median(np.abs(off[band] - np.median(off[band]))))
        above = min(params.refit_above_m, params.refit_above_sigmas * 1.4826 * mad)
        above = max(above, params.distance_threshold_m / 2)
        band &= (off <= above) & (off >= (-below if hinted else -above))
        if band.sum() < 3:
            break
        pts = xyz[band]
        centre = pts.mean(axis=0)
        normal = _plane_normal(pts)
        normal = normal if normal @ plane[:3] >= 0 else -normal
        settled = float(normal @ plane[:3]) > np.cos(1e-4)
        plane = np.append(normal, -normal @ centre)
        if settled:
            break
    return plane, inliers(plane)


def surface_tilt_rad(xyz: ArrayLike, cell_m: float = 0.02) -> float:
    """Tilt from horizontal (angle between its normal and +z) of the surface sampled by
    ``xyz``, weighting area rather than points: the least-squares plane through the mean point
    of every ``cell_m`` cell of the surface. A stereo cloud samples near ground far more densely
    than far ground, and on rough soil a plain least-squares plane follows the near patch (on
    twin flash frames it differs from this one by up to 1.4 degrees)."""
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3:
        raise StalkbotError(f"a surface tilt needs at least 3 points, got {len(pts)}")
    if not cell_m > 0:
        raise StalkbotError(f"cell size must be positive, got {cell_m}")

    n0 = _plane_normal(pts)
    u = np.cross(n0, [1.0, 0.0, 0.0] if abs(n0[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    cells = np.floor(np.column_stack([pts @ u, pts @ np.cross(n0, u)]) / cell_m).astype(np.int64)
    _, inv, count = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    means = np.zeros((len(count), 3))
    np.add.at(means, inv.reshape(-1), pts)
    means /= count[:, None]
    n = _plane_normal(means) if len(means) >= 3 else n0
    return float(np.arccos(min(1.0, abs(float(n[2])))))


def _plane_normal(pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit normal (either sign) of the least-squares plane through ``pts``."""
    return np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][2]


def _dot(xyz: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.einsum("ij,j->i", xyz, v)


def rotation_between(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    u = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    v = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(u, v)
    s, c = float(np.linalg.norm(axis)), float(u @ v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return 2.0 * np.outer(perp, perp) - np.eye(3)  # 180 degrees about perp
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def level_ground(
    cloud: PointCloud,
    params: LevelParams | None = None,
    *,
    viewpoint: ArrayLike | None = None,
) -> LevelResult:
    """Level ``cloud`` so its ground is the plane z = 0 with +z up; see the module doc.

    ``viewpoint``: the camera position in the cloud's frame (default the origin); it decides
    which side is up only when ``params.up_hint`` is None.
    """
    params = params or LevelParams()
    rng = np.random.default_rng(params.seed)
    n = len(cloud)
    if n < 3:
        raise StalkbotError(f"no ground plane: the cloud has only {n} points")
    used_brown = False
    xyz = cloud.xyz
    if cloud.rgb is not None:
        brown = brown_mask(cloud.rgb, params)
        if int(brown.sum()) >= params.min_brown_points:
            xyz, used_brown = cloud.xyz[brown], True
    fit = voxel_downsample(PointCloud(xyz), params.voxel_m)[0]
    normals = None
    if params.max_normal_angle_rad is not None:
        normals = estimate_normals(fit, radius_m=params.normal_radius_m).normals
    xyz = fit.xyz
    plane, inl = fit_plane_ransac(xyz, params, rng, context=cloud.xyz, normals=normals)
    count = int(inl.sum())
    if count < params.min_inlier_fraction * len(xyz):
        what = "brown points" if used_brown else "points"
        raise StalkbotError(
            f"no ground plane: the best plane holds {count} of {len(xyz)} {what} "
            f"({100 * count / len(xyz):.0f} %, need {100 * params.min_inlier_fraction:.0f} %); "
            "is the ground in view?"
        )
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    side = float(vp @ plane[:3] + plane[3])
    if params.up_hint is not None:
        side = float(plane[:3] @ np.asarray(params.up_hint, dtype=np.float64))
    elif abs(side) < params.distance_threshold_m:
        off = _dot(cloud.xyz, plane[:3]) + plane[3]
        off = off[np.abs(off) > params.distance_threshold_m]
        side = float(np.sum(np.sign(off)))
    if side < 0:
        plane = -plane
    rot = rotation_between(plane[:3], [0.0, 0.0, 1.0])
    t = np.eye(4)
    t[:3, :3] = rot
    # A point p on the plane has n.p = -d, so after rotation its z is -d: shift by +d.
    t[2, 3] = plane[3]
    return LevelResult(
        cloud=cloud.transformed(t),
        transform=t.tolist(),
        plane=plane.tolist(),
        inliers=count,
        used_brown=used_brown,
    )
