"""The parts of one twin plant: stalks, leaf blades, sheaths, vines, and weeds on the soil.

:func:`pipeline.twin.field.generate_field` and :mod:`pipeline.twin.hard_cases` build plants
from these. Each function draws from the generator it is given, in a fixed order: the field's
streams (and so its files) depend on that order, so change it only knowingly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.twin import labels
from pipeline.twin.params import FieldParams
from pipeline.twin.specs import Ground, LeafSpec, SheathSpec, StalkSpec, VineSpec

F64 = NDArray[np.float64]

STALK_RGB = np.array([0.62, 0.72, 0.45])
LEAF_RGB = np.array([0.24, 0.42, 0.16])
DEAD_RGB = np.array([0.50, 0.37, 0.22])
VINE_RGB = np.array([0.26, 0.42, 0.16])
# Stalk heights (m) by growth stage, from issue 2 (the diameters: pipeline.twin.params).
STAGE_HEIGHT_M: dict[str, tuple[float, float]] = {"young": (0.8, 1.6), "mature": (2.5, 4.0)}


@dataclass
class Organs:
    """What one plant (or one hard case) adds to the field."""

    stalks: list[StalkSpec] = field(default_factory=list)
    leaves: list[LeafSpec] = field(default_factory=list)
    sheaths: list[SheathSpec] = field(default_factory=list)
    vines: list[VineSpec] = field(default_factory=list)


def jitter(rng: np.random.Generator, rgb: F64, amount: float) -> F64:
    return np.clip(
        rgb * (1.0 + amount * rng.uniform(-1.0, 1.0, 3)) * rng.uniform(0.9, 1.1), 0.0, 1.0
    )


def blade_widths(u: F64, width: float) -> F64:
    """A blade's full width at fractions ``u`` (0 at its base, 1 at its pointed tip)."""
    return width * np.sin(np.pi * np.clip(0.08 + 0.92 * u, 0.0, 1.0)) ** 0.6


def blade(
    rng: np.random.Generator,
    ground: Ground,
    attach: F64,
    azimuth: float,
    length: float,
    width: float,
    elevation: float,
    droop: float,
    twist: float,
    label: int,
    tint: F64,
) -> LeafSpec:
    """A leaf blade from ``attach``: leaving at ``elevation`` towards ``azimuth``, bending down
    by ``droop`` rad/m, its wander about the azimuth drawn from ``rng``."""
    n = 14
    s = np.linspace(0.0, length, n)
    ds = length / (n - 1)
    theta = elevation - droop * s
    phi = azimuth + rng.normal(0.0, 0.4) * s
    d = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], 1)
    centers = attach + np.vstack([np.zeros(3), np.cumsum(d[:-1] * ds, axis=0)])
    floor = ground.height(centers[:, 0], centers[:, 1]) + 0.004
    centers[:, 2] = np.maximum(centers[:, 2], floor)
    horiz = np.stack([-np.sin(phi), np.cos(phi), np.zeros(n)], 1)
    # Twist the across-vector about the blade direction (Rodrigues, axis d perpendicular to it).
    tau = twist * s / length
    sides = horiz * np.cos(tau)[:, None] + np.cross(d, horiz) * np.sin(tau)[:, None]
    widths = blade_widths(s / length, width)
    fold = 0.12 * widths
    return LeafSpec(label, centers, sides, widths, fold, tint)


def stalk(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    ids: tuple[int, int, int],
    xy: tuple[float, float],
    lean_az: float | None,
    height_factor: float,
) -> StalkSpec:
    """A stalk standing at ``xy`` on the ground; ``ids`` are (id, plant, row). Its lean is
    drawn as a single stalk's; its azimuth is ``lean_az``, or drawn if None."""
    dmin, dmax = params.diameter_range_m()
    hmin, hmax = STAGE_HEIGHT_M[params.stage]
    lean = min(abs(rng.normal(0.0, params.lean_max_rad / 2.0)), params.lean_max_rad)
    if lean_az is None:
        lean_az = rng.uniform(0.0, 2.0 * np.pi)
    axis = leaning(lean, lean_az)
    bx, by = xy
    base = np.array([bx, by, float(ground.height(bx, by))])
    height = rng.uniform(hmin, hmax) * height_factor
    nodes = node_positions(params, rng, height)
    sid, plant, row = ids
    return StalkSpec(
        id=sid,
        plant=plant,
        row=row,
        base=base,
        axis=axis,
        height_m=float(height),
        radius_base_m=0.5 * rng.uniform(dmin, dmax),
        taper=params.taper,
        nodes_m=nodes,
        rind_strength_n=rind_strength(params, rng),
        tint=jitter(rng, STALK_RGB, 0.06),
    )


def leaning(lean: float, azimuth: float) -> F64:
    """The unit axis ``lean`` rad from vertical towards ``azimuth``."""
    return np.array([np.sin(lean) * np.cos(azimuth), np.sin(lean) * np.sin(azimuth), np.cos(lean)])


def node_positions(params: FieldParams, rng: np.random.Generator, height: float) -> F64:
    """Distances of a stalk's nodes along its axis."""
    gaps = rng.uniform(params.node_spacing_min_m, params.node_spacing_max_m, 64)
    nodes = params.first_node_m + np.concatenate([[0.0], np.cumsum(gaps)])
    return nodes[nodes < height]


def rind_strength(params: FieldParams, rng: np.random.Generator) -> float:
    return float(max(10.0, rng.normal(params.rind_strength_mean_n, params.rind_strength_sd_n)))


def plant(
    params: FieldParams,
    rng: np.random.Generator,
    extra: np.random.Generator,
    ground: Ground,
    xy: tuple[float, float],
    ids: tuple[int, int, int],
    max_height_m: float,
    leaf_scale: float,
) -> Organs:
    """One plant at ``xy``: a stalk, or 2-3 tillers, with their leaves, sheaths (from
    ``extra``), vines and maybe a near-vertical leaf near the ground. ``ids`` are (the first
    stalk's id, plant, row)."""
    first_id, plant_id, row = ids
    out = Organs()
    n_stalks = 1
    if rng.random() < params.tiller_probability:
        n_stalks = int(rng.integers(2, 4))
    out_az = rng.uniform(0.0, 2.0 * np.pi)
    for k in range(n_stalks):
        az = out_az + 2.0 * np.pi * k / n_stalks
        # Tillers stand around the root base and lean outwards.
        off = params.tiller_spread_m if n_stalks > 1 else 0.0
        spec = stalk(
            params,
            rng,
            ground,
            (first_id + k, plant_id, row),
            (xy[0] + off * np.cos(az), xy[1] + off * np.sin(az)),
            az if n_stalks > 1 else None,
            0.85 if k else 1.0,
        )
        out.stalks.append(spec)
        grow_on(out, params, rng, extra, ground, spec, max_height_m, leaf_scale)
    if rng.random() < params.vertical_leaf_probability:
        out.leaves.append(ground_leaf(params, rng, ground, out.stalks[-1]))
    return out


def grow_on(
    out: Organs,
    params: FieldParams,
    rng: np.random.Generator,
    extra: np.random.Generator,
    ground: Ground,
    s: StalkSpec,
    max_height_m: float,
    leaf_scale: float,
) -> None:
    """Stalk ``s``'s leaves and sheaths, and maybe a vine, into ``out``."""
    new_leaves, new_sheaths = stalk_leaves(params, rng, extra, ground, s, max_height_m, leaf_scale)
    out.leaves += new_leaves
    out.sheaths += new_sheaths
    if rng.random() < params.vine_probability:
        out.vines.append(vine(rng, s, params))


def ground_leaf(
    params: FieldParams, rng: np.random.Generator, ground: Ground, s0: StalkSpec
) -> LeafSpec:
    """A near-vertical leaf on stalk ``s0`` near the ground (thesis Figure 6.7)."""
    h = rng.uniform(0.02, 0.12)
    attach = s0.base + h * s0.axis
    return blade(
        rng,
        ground,
        attach,
        rng.uniform(0, 2 * np.pi),
        rng.uniform(0.3, 0.6),
        rng.uniform(0.03, 0.06),
        rng.uniform(params.vertical_leaf_elevation_min_rad, params.vertical_leaf_elevation_max_rad),
        rng.uniform(0.2, 0.8),
        rng.uniform(0.0, 0.4),
        labels.LEAF,
        jitter(rng, LEAF_RGB, 0.08),
    )


def stalk_leaves(
    params: FieldParams,
    rng: np.random.Generator,
    extra: np.random.Generator,
    ground: Ground,
    s: StalkSpec,
    max_height_m: float,
    scale: float,
) -> tuple[list[LeafSpec], list[SheathSpec]]:
    """The blades on ``s``'s nodes up to ``max_height_m`` plus a margin; sheaths from
    ``extra``."""
    out = []
    sheaths = []
    az = rng.uniform(0.0, 2.0 * np.pi)
    for node_i, node in enumerate(s.nodes_m):
        if node * s.axis[2] > max_height_m + 0.6:
            break
        az += np.pi + rng.normal(0.0, 0.8)  # roughly alternating, scattered azimuths
        dead = node < params.dead_leaf_max_height_m and rng.random() < params.dead_leaf_probability
        if not dead and rng.random() >= params.leaf_probability:
            continue
        r = float(s.radius_at(node))
        dir_h = np.array([np.cos(az), np.sin(az), 0.0])
        attach = s.base + node * s.axis + r * dir_h
        length = scale * rng.uniform(params.leaf_length_min_m, params.leaf_length_max_m)
        width = scale * rng.uniform(params.leaf_width_min_m, params.leaf_width_max_m)
        droop = rng.uniform(params.leaf_droop_min_rad_per_m, params.leaf_droop_max_rad_per_m)
        twist = rng.uniform(-params.leaf_twist_max_rad, params.leaf_twist_max_rad)
        if dead:
            out.append(
                blade(
                    rng,
                    ground,
                    attach,
                    az,
                    length * params.dead_leaf_size,
                    width * params.dead_leaf_size,
                    rng.uniform(-0.2, 0.5),
                    droop * 1.8,
                    twist * 1.5,
                    labels.DEAD_LEAF,
                    jitter(rng, DEAD_RGB, 0.1),
                )
            )
        else:
            out.append(
                blade(
                    rng,
                    ground,
                    attach,
                    az,
                    length,
                    width,
                    rng.uniform(params.leaf_elevation_min_rad, params.leaf_elevation_max_rad),
                    droop,
                    twist,
                    labels.LEAF,
                    jitter(rng, LEAF_RGB, 0.1),
                )
            )
            if extra.random() < params.sheath_probability:
                sheaths.append(sheath(extra, s, params, node_i))
    return out, sheaths


def sheath(rng: np.random.Generator, s: StalkSpec, params: FieldParams, i: int) -> SheathSpec:
    """The sheath of the leaf at node ``i``: from the node most of the way to the next."""
    node = s.nodes_m[i]
    gap = s.nodes_m[i + 1] - node if i + 1 < len(s.nodes_m) else params.node_spacing_min_m
    h = node + np.linspace(-0.004, rng.uniform(0.5, 0.85) * gap, 4)
    # Clear the node swelling, and hug the stalk more tightly towards the sheath's top.
    r = s.radius_at(h) * (1.0 + params.node_bulge * np.linspace(1.0, 0.3, 4)) + 0.0012
    return SheathSpec(s.id, s.base + h[:, None] * s.axis, r, jitter(rng, LEAF_RGB * 1.5, 0.1))


def weeds(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    x: tuple[float, float],
    y: tuple[float, float],
) -> list[LeafSpec]:
    """Short grass blades scattered on the soil."""
    n = rng.poisson(params.weeds_per_m2 * (x[1] - x[0]) * (y[1] - y[0]))
    out = []
    for wx, wy in zip(rng.uniform(*x, n), rng.uniform(*y, n), strict=True):
        base = np.array([wx, wy, float(ground.height(wx, wy)) - 0.005])
        out.append(
            blade(
                rng,
                ground,
                base,
                rng.uniform(0, 2 * np.pi),
                rng.uniform(0.05, 0.2),
                rng.uniform(0.004, 0.012),
                rng.uniform(0.8, 1.5),
                rng.uniform(2.0, 6.0),
                rng.uniform(-0.5, 0.5),
                labels.LEAF,
                jitter(rng, LEAF_RGB * 1.2, 0.15),
            )
        )
    return out


def vine(rng: np.random.Generator, s: StalkSpec, params: FieldParams) -> VineSpec:
    top = rng.uniform(params.vine_height_min_m, params.vine_height_max_m)
    pitch = rng.uniform(0.1, 0.2)
    radius = rng.uniform(0.0015, 0.0025)
    h = np.arange(-0.02, top, 0.01)
    ang = rng.uniform(0, 2 * np.pi) + 2.0 * np.pi * h / pitch
    ref = np.array([1.0, 0.0, 0.0])
    u = np.cross(s.axis, ref)
    u /= np.linalg.norm(u)
    v = np.cross(s.axis, u)
    # Clear the node swellings so the vine never sinks into the stalk.
    r = s.radius_at(h) * (1.0 + params.node_bulge) + radius
    centers = (
        s.base
        + h[:, None] * s.axis
        + r[:, None] * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    )
    return VineSpec(centers, radius, jitter(rng, VINE_RGB, 0.1))
