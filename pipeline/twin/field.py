"""The twin's sorghum field: plants, stalks, leaves, vines and ground, and their meshes.

World frame (SPEC 2): x along the rows (the direction the robot drives), y across them (the
cameras look towards +y), z up; metres. Row 0, the row the cameras image, runs along
``y = row_y_m``; row 1, the far row, 0.76 m behind it (thesis 3.1: rows 30 inches apart) is
background clutter, dimmer because the flash falls off with distance.

A plant is a root base with one stalk, or with 2-3 tillers. A stalk is a straight, slightly
tapered tube (its truth is a segment from ``base`` at the ground to ``top``) with nodes every
10-20 cm; each node may carry a leaf blade: an arched, drooping, twisted strip leaving at a
random azimuth. Low nodes carry brown necrotic leaves; some plants have a near-vertical leaf
near the ground (the false positive of thesis Figure 6.7). Vines optionally spiral up stalks.
The ground is an uneven, slightly tilted heightfield with low ridges along the rows.

:func:`generate_field` draws all of that from a seed; :func:`mesh_field` turns it into one
:class:`pipeline.twin.mesh.FieldMesh`, only over the x span and up to the height the cameras
can see.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.twin import labels
from pipeline.twin.mesh import FieldMesh, Material, MeshBuilder, heightfield, strip, tube
from pipeline.twin.specs import FieldGeometry, Ground, LeafSpec, SheathSpec, StalkSpec, VineSpec

F64 = NDArray[np.float64]
Stage = Literal["young", "mature"]

# Stalk diameters (m) by growth stage, from issue 2: young 10-25 mm, mature energy sorghum 20-35 mm.
STAGE_DIAMETER_M: dict[str, tuple[float, float]] = {
    "young": (0.010, 0.025),
    "mature": (0.020, 0.035),
}
STAGE_HEIGHT_M: dict[str, tuple[float, float]] = {"young": (0.8, 1.6), "mature": (2.5, 4.0)}


class FieldParams(BaseModel):
    """Everything that shapes the field. Defaults: issue 2 and thesis 3.1 / 5.3 / 6.1.

    Rows 0.76 m apart, a plant every 5-12 cm, stalk lean up to 0.17 rad (the cylinder
    pipeline's vertical limit, Table 5.1), nodes every 10-20 cm (issue 2). Rind strength
    (76 N mean, 10 N sd) and the leaf, vine and ground shapes have no thesis values; they are
    chosen to resemble the thesis's field images (Figure 6.7: a near-vertical leaf) and so
    that about 70 % of the brown points a flash frame sees are ground, the rest dead leaves
    (6.1.2).
    """

    model_config = ConfigDict(extra="forbid")

    stage: Stage = "mature"
    row_spacing_m: float = Field(0.76, gt=0.2, le=2.0)
    far_row: bool = True
    plant_spacing_min_m: float = Field(0.05, gt=0.0)
    plant_spacing_max_m: float = Field(0.12, gt=0.0)
    lateral_scatter_m: float = Field(0.02, ge=0.0, le=0.2, description="sd across the row")
    diameter_min_m: float | None = Field(None, gt=0.0, description="None: by stage")
    diameter_max_m: float | None = Field(None, gt=0.0, description="None: by stage")
    taper: float = Field(0.75, gt=0.1, le=1.0, description="top radius / base radius")
    lean_max_rad: float = Field(0.17, ge=0.0, le=0.6)
    tiller_probability: float = Field(0.25, ge=0.0, le=1.0)
    tiller_spread_m: float = Field(0.015, ge=0.0, le=0.1)
    node_spacing_min_m: float = Field(0.10, gt=0.0)
    node_spacing_max_m: float = Field(0.20, gt=0.0)
    first_node_m: float = Field(0.06, ge=0.0)
    node_bulge: float = Field(0.06, ge=0.0, le=0.5, description="radius swelling at a node")
    leaf_probability: float = Field(0.55, ge=0.0, le=1.0, description="per node")
    leaf_length_min_m: float = Field(0.35, gt=0.0)
    leaf_length_max_m: float = Field(0.80, gt=0.0)
    leaf_width_min_m: float = Field(0.04, gt=0.0)
    leaf_width_max_m: float = Field(0.08, gt=0.0)
    leaf_droop_min_rad_per_m: float = Field(1.5, ge=0.0)
    leaf_droop_max_rad_per_m: float = Field(4.5, ge=0.0)
    leaf_twist_max_rad: float = Field(1.5, ge=0.0)
    leaf_elevation_min_rad: float = Field(0.5, ge=-1.5, le=1.57, description="at the node")
    leaf_elevation_max_rad: float = Field(1.15, ge=-1.5, le=1.57)
    vertical_leaf_elevation_min_rad: float = Field(1.35, ge=0.0, le=1.57)
    vertical_leaf_elevation_max_rad: float = Field(1.52, ge=0.0, le=1.57)
    vertical_leaf_probability: float = Field(0.12, ge=0.0, le=1.0, description="per plant")
    dead_leaf_max_height_m: float = Field(0.25, ge=0.0)
    dead_leaf_probability: float = Field(0.35, ge=0.0, le=1.0, description="per low node")
    dead_leaf_size: float = Field(
        0.5, gt=0.0, le=2.0, description="length and width of a dead leaf / a green one's"
    )
    sheath_probability: float = Field(0.3, ge=0.0, le=1.0, description="per green leaf")
    weeds_per_m2: float = Field(
        0.0, ge=0.0, le=500.0, description="grass blades on the soil (e.g. 15 for a weedy plot)"
    )
    vine_probability: float = Field(0.05, ge=0.0, le=1.0, description="per stalk")
    vine_height_min_m: float = Field(0.4, gt=0.0)
    vine_height_max_m: float = Field(1.0, gt=0.0)
    ground_roughness_m: float = Field(0.015, ge=0.0, le=0.2)
    ground_tilt_max_rad: float = Field(0.04, ge=0.0, le=0.3)
    ridge_height_m: float = Field(0.02, ge=0.0, le=0.2)
    robot_clearance_m: float = Field(
        0.2,
        ge=0.0,
        le=1.0,
        description="no leaf reaches into this band beside the cameras' line of travel "
        "(the robot's side brushes them away)",
    )
    rind_strength_mean_n: float = Field(76.0, gt=0.0)
    rind_strength_sd_n: float = Field(10.0, ge=0.0)
    stalk_sides: int = Field(24, ge=6, le=256, description="tessellation around a stalk")

    @model_validator(mode="after")
    def _ranges(self) -> FieldParams:
        for lo, hi in (
            ("plant_spacing_min_m", "plant_spacing_max_m"),
            ("diameter_min_m", "diameter_max_m"),
            ("node_spacing_min_m", "node_spacing_max_m"),
            ("leaf_length_min_m", "leaf_length_max_m"),
            ("leaf_width_min_m", "leaf_width_max_m"),
            ("leaf_droop_min_rad_per_m", "leaf_droop_max_rad_per_m"),
            ("leaf_elevation_min_rad", "leaf_elevation_max_rad"),
            ("vertical_leaf_elevation_min_rad", "vertical_leaf_elevation_max_rad"),
            ("vine_height_min_m", "vine_height_max_m"),
        ):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and a > b:
                raise ValueError(f"{lo} ({a}) must not exceed {hi} ({b})")
        return self

    def diameter_range_m(self) -> tuple[float, float]:
        lo, hi = STAGE_DIAMETER_M[self.stage]
        return (self.diameter_min_m or lo, self.diameter_max_m or hi)


STALK_RGB = np.array([0.62, 0.72, 0.45])
LEAF_RGB = np.array([0.24, 0.42, 0.16])
DEAD_RGB = np.array([0.50, 0.37, 0.22])
VINE_RGB = np.array([0.26, 0.42, 0.16])
SOIL_RGB = np.array([0.55, 0.40, 0.27])


def _jitter(rng: np.random.Generator, rgb: F64, amount: float) -> F64:
    return np.clip(
        rgb * (1.0 + amount * rng.uniform(-1.0, 1.0, 3)) * rng.uniform(0.9, 1.1), 0.0, 1.0
    )


def make_ground(
    params: FieldParams,
    rows_y: tuple[float, ...],
    origin: tuple[float, float],
    rng: np.random.Generator,
) -> Ground:
    tilt = params.ground_tilt_max_rad
    n = 6
    wavelength = rng.uniform(0.3, 2.0, n)
    theta = rng.uniform(0.0, np.pi, n)
    k = 2.0 * np.pi / wavelength
    amp = rng.normal(0.0, params.ground_roughness_m / np.sqrt(n / 2.0), n)
    bumps = np.stack([amp, k * np.cos(theta), k * np.sin(theta), rng.uniform(0, 2 * np.pi, n)], 1)
    return Ground(
        # Mostly across the row (the robot rolls on it); along it only gently, so long rows
        # stay near z = 0.
        tilt_x=float(np.tan(rng.uniform(-tilt, tilt) / 4.0)),
        tilt_y=float(np.tan(rng.uniform(-tilt, tilt))),
        origin=origin,
        rows_y=rows_y,
        ridge_height_m=params.ridge_height_m,
        bumps=bumps,
    )


def _leaf(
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
    u = s / length
    widths = width * np.sin(np.pi * np.clip(0.08 + 0.92 * u, 0.0, 1.0)) ** 0.6
    fold = 0.12 * widths
    return LeafSpec(label, centers, sides, widths, fold, tint)


def generate_field(
    params: FieldParams,
    rng: np.random.Generator,
    x_range_m: tuple[float, float],
    row_y_m: float,
    max_height_m: float,
) -> FieldGeometry:
    """Draw a field over ``x_range_m`` with row 0 at ``row_y_m``.

    Leaves are only grown on nodes up to ``max_height_m`` above the ground plus a margin
    (higher ones cannot droop into any view), so tall mature stalks stay cheap.
    """
    # Sheaths and weeds draw from their own stream, so adding them never reshuffles the plants.
    extra = rng.spawn(1)[0]
    rows_y = (row_y_m, row_y_m + params.row_spacing_m) if params.far_row else (row_y_m,)
    y_range = (-0.3, rows_y[-1] + 0.8)
    ground = make_ground(params, rows_y, (x_range_m[0], row_y_m), rng)
    dmin, dmax = params.diameter_range_m()
    hmin, hmax = STAGE_HEIGHT_M[params.stage]
    leaf_scale = 1.0 if params.stage == "mature" else 0.7
    stalks: list[StalkSpec] = []
    leaves: list[LeafSpec] = []
    vines: list[VineSpec] = []
    sheaths: list[SheathSpec] = []
    plant = 0
    for row, ry in enumerate(rows_y):
        x = x_range_m[0] + rng.uniform(0.0, params.plant_spacing_max_m)
        while x < x_range_m[1]:
            py = ry + rng.normal(0.0, params.lateral_scatter_m)
            n_stalks = 1
            if rng.random() < params.tiller_probability:
                n_stalks = int(rng.integers(2, 4))
            out_az = rng.uniform(0.0, 2.0 * np.pi)
            for k in range(n_stalks):
                az = out_az + 2.0 * np.pi * k / n_stalks
                # Tillers stand around the root base and lean outwards.
                off = params.tiller_spread_m if n_stalks > 1 else 0.0
                bx, by = x + off * np.cos(az), py + off * np.sin(az)
                lean = min(abs(rng.normal(0.0, params.lean_max_rad / 2.0)), params.lean_max_rad)
                lean_az = az if n_stalks > 1 else rng.uniform(0.0, 2.0 * np.pi)
                axis = np.array(
                    [np.sin(lean) * np.cos(lean_az), np.sin(lean) * np.sin(lean_az), np.cos(lean)]
                )
                base = np.array([bx, by, float(ground.height(bx, by))])
                height = rng.uniform(hmin, hmax) * (0.85 if k else 1.0)
                gaps = rng.uniform(params.node_spacing_min_m, params.node_spacing_max_m, 64)
                nodes = params.first_node_m + np.concatenate([[0.0], np.cumsum(gaps)])
                nodes = nodes[nodes < height]
                sid = len(stalks)
                spec = StalkSpec(
                    id=sid,
                    plant=plant,
                    row=row,
                    base=base,
                    axis=axis,
                    height_m=float(height),
                    radius_base_m=0.5 * rng.uniform(dmin, dmax),
                    taper=params.taper,
                    nodes_m=nodes,
                    rind_strength_n=float(
                        max(
                            10.0, rng.normal(params.rind_strength_mean_n, params.rind_strength_sd_n)
                        )
                    ),
                    tint=_jitter(rng, STALK_RGB, 0.06),
                )
                stalks.append(spec)
                new_leaves, new_sheaths = _stalk_leaves(
                    params, rng, extra, ground, spec, max_height_m, leaf_scale
                )
                leaves += new_leaves
                sheaths += new_sheaths
                if rng.random() < params.vine_probability:
                    vines.append(_vine(rng, spec, params))
            if rng.random() < params.vertical_leaf_probability:
                s0 = stalks[-1]
                h = rng.uniform(0.02, 0.12)
                attach = s0.base + h * s0.axis
                leaves.append(
                    _leaf(
                        rng,
                        ground,
                        attach,
                        rng.uniform(0, 2 * np.pi),
                        rng.uniform(0.3, 0.6),
                        rng.uniform(0.03, 0.06),
                        rng.uniform(
                            params.vertical_leaf_elevation_min_rad,
                            params.vertical_leaf_elevation_max_rad,
                        ),
                        rng.uniform(0.2, 0.8),
                        rng.uniform(0.0, 0.4),
                        labels.LEAF,
                        _jitter(rng, LEAF_RGB, 0.08),
                    )
                )
            plant += 1
            x += rng.uniform(params.plant_spacing_min_m, params.plant_spacing_max_m)
    leaves += _weeds(params, extra, ground, x_range_m, (params.robot_clearance_m, y_range[1]))
    # The row runs at row_y_m from the cameras' line y = 0. Blades reaching into the robot's
    # band end before it, with a pointed tip (flattening them against it would make bright
    # vertical sheets no real row has).
    pushed = []
    for leaf in leaves:
        edge = 0.5 * leaf.widths * np.abs(leaf.sides[:, 1])
        inside = leaf.centers[:, 1] < params.robot_clearance_m + edge
        if not inside.any():
            pushed.append(leaf)
            continue
        n = int(np.argmax(inside))
        if n < 3:
            continue
        widths = leaf.widths[:n].copy()
        widths[-1] = 0.0
        pushed.append(
            replace(
                leaf,
                centers=leaf.centers[:n],
                sides=leaf.sides[:n],
                widths=widths,
                fold_m=leaf.fold_m[:n],
            )
        )
    return FieldGeometry(stalks, pushed, vines, ground, x_range_m, y_range, sheaths)


def _stalk_leaves(
    params: FieldParams,
    rng: np.random.Generator,
    extra: np.random.Generator,
    ground: Ground,
    s: StalkSpec,
    max_height_m: float,
    scale: float,
) -> tuple[list[LeafSpec], list[SheathSpec]]:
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
                _leaf(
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
                    _jitter(rng, DEAD_RGB, 0.1),
                )
            )
        else:
            out.append(
                _leaf(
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
                    _jitter(rng, LEAF_RGB, 0.1),
                )
            )
            if extra.random() < params.sheath_probability:
                sheaths.append(_sheath(extra, s, params, node_i))
    return out, sheaths


def _sheath(rng: np.random.Generator, s: StalkSpec, params: FieldParams, i: int) -> SheathSpec:
    """The sheath of the leaf at node ``i``: from the node most of the way to the next."""
    node = s.nodes_m[i]
    gap = s.nodes_m[i + 1] - node if i + 1 < len(s.nodes_m) else params.node_spacing_min_m
    h = node + np.linspace(-0.004, rng.uniform(0.5, 0.85) * gap, 4)
    # Clear the node swelling, and hug the stalk more tightly towards the sheath's top.
    r = s.radius_at(h) * (1.0 + params.node_bulge * np.linspace(1.0, 0.3, 4)) + 0.0012
    return SheathSpec(s.id, s.base + h[:, None] * s.axis, r, _jitter(rng, LEAF_RGB * 1.5, 0.1))


def _weeds(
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
            _leaf(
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
                _jitter(rng, LEAF_RGB * 1.2, 0.15),
            )
        )
    return out


def _vine(rng: np.random.Generator, s: StalkSpec, params: FieldParams) -> VineSpec:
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
    return VineSpec(centers, radius, _jitter(rng, VINE_RGB, 0.1))


def _stalk_stations(s: StalkSpec, bulge: float, top_s: float) -> tuple[F64, F64]:
    """Distances along the axis and radii of the rings of a stalk mesh, up to ``top_s``."""
    sv = np.arange(-0.03, top_s + 0.05, 0.05)
    nodes = s.nodes_m[s.nodes_m < top_s + 0.05]
    if bulge > 0.0 and len(nodes):
        sv = np.concatenate([sv, nodes - 0.008, nodes, nodes + 0.008])
    sv = np.unique(np.round(sv, 6))
    r = s.radius_at(sv)
    if bulge > 0.0 and len(nodes):
        near = np.min(np.abs(sv[:, None] - nodes[None, :]), axis=1)
        r = r * (1.0 + bulge * np.clip(1.0 - near / 0.008, 0.0, 1.0))
    return sv, r


def mesh_field(
    f: FieldGeometry,
    params: FieldParams,
    max_height_m: float,
    ground_step_m: float = 0.03,
) -> FieldMesh:
    """One mesh of ``f``: stalks cut ``max_height_m`` above the ground (above every view),
    leaves, vines, ground."""
    mb = MeshBuilder()
    for s in f.stalks:
        top_s = min(s.height_m, max_height_m / max(s.axis[2], 0.1))
        sv, r = _stalk_stations(s, params.node_bulge, top_s)
        centers = s.base + sv[:, None] * s.axis
        v, n, st, t = tube(centers, r, params.stalk_sides)
        mb.add(v, n, st, t, labels.stalk_label(s.id), Material.STALK, s.tint)
    for leaf in f.leaves:
        above = leaf.centers[:, 2] - f.ground.height(leaf.centers[:, 0], leaf.centers[:, 1])
        if above.min() > max_height_m:
            continue
        v, n, st, t = strip(leaf.centers, leaf.sides, leaf.widths, leaf.fold_m)
        mat = Material.DEAD_LEAF if leaf.label == labels.DEAD_LEAF else Material.LEAF
        mb.add(v, n, st, t, leaf.label, mat, leaf.tint)
    for sh in f.sheaths:
        v, n, st, t = tube(sh.centers, sh.radii, 16)
        mb.add(v, n, st, t, labels.stalk_label(sh.stalk), Material.LEAF, sh.tint)
    for vine in f.vines:
        v, n, st, t = tube(vine.centers, np.full(len(vine.centers), vine.radius_m), 6)
        mb.add(v, n, st, t, labels.VINE, Material.VINE, vine.tint)
    x0, x1 = f.x_range_m
    y0, y1 = f.y_range_m
    xs = np.arange(x0 - 0.5, x1 + 0.5 + ground_step_m, ground_step_m)
    ys = np.arange(y0, y1 + ground_step_m, ground_step_m)
    gz = f.ground.height(xs[None, :], ys[:, None])
    v, n, st, t = heightfield(xs, ys, gz)
    mb.add(v, n, st, t, labels.GROUND, Material.SOIL, SOIL_RGB)
    return mb.build()
