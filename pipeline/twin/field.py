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
The ground is an uneven, slightly tilted heightfield with low ridges along the rows. The parts
of a plant are drawn in :mod:`pipeline.twin.organs`.

Three hard cases (issue 16, :mod:`pipeline.twin.hard_cases`, :mod:`pipeline.twin.hidden_stalks`),
each from its own random stream: blades standing near-vertical a few centimetres from a stalk
at any height, tight clumps of 2-3 near-parallel stalks 2-4 cm apart, and row-0 stalks that
leaves hide from the cameras but for a 10-25 cm window. :mod:`pipeline.twin.variants` names
mixes of them.

:func:`generate_field` draws all of that from a seed; :func:`mesh_field` turns it into one
:class:`pipeline.twin.mesh.FieldMesh`, only over the x span and up to the height the cameras
can see.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from pipeline.twin import hard_cases, hidden_stalks, labels, organs
from pipeline.twin.mesh import FieldMesh, Material, MeshBuilder, heightfield, strip, tube
from pipeline.twin.organs import Organs
from pipeline.twin.params import FieldParams
from pipeline.twin.specs import CameraView, ClumpSpec, FieldGeometry, Ground, LeafSpec, StalkSpec

F64 = NDArray[np.float64]
SOIL_RGB = np.array([0.55, 0.40, 0.27])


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


def generate_field(
    params: FieldParams,
    rng: np.random.Generator,
    x_range_m: tuple[float, float],
    row_y_m: float,
    max_height_m: float,
    view: CameraView | None = None,
) -> FieldGeometry:
    """Draw a field over ``x_range_m`` with row 0 at ``row_y_m``.

    Leaves are only grown on nodes up to ``max_height_m`` above the ground plus a margin
    (higher ones cannot droop into any view), so tall mature stalks stay cheap. ``view`` is
    where the cameras see from (default: from the ground up to ``max_height_m`` at row 0); the
    hard cases are placed in it.
    """
    # Sheaths and weeds draw from their own stream, so adding them never reshuffles the plants;
    # so does each hard case (spawned after it: with their probabilities at 0 the field is the
    # one grown before they existed).
    extra = rng.spawn(1)[0]
    r_standing, r_clump, r_hidden = rng.spawn(3)
    view = view or CameraView.spanning(row_y_m, max_height_m)
    rows_y = (row_y_m, row_y_m + params.row_spacing_m) if params.far_row else (row_y_m,)
    y_range = (-0.3, rows_y[-1] + 0.8)
    ground = make_ground(params, rows_y, (x_range_m[0], row_y_m), rng)
    leaf_scale = 1.0 if params.stage == "mature" else 0.7
    grown = Organs()
    clumps: list[ClumpSpec] = []
    plant = 0
    for row, ry in enumerate(rows_y):
        x = x_range_m[0] + rng.uniform(0.0, params.plant_spacing_max_m)
        while x < x_range_m[1]:
            clump = r_clump.random() < params.clump_probability
            py = ry + rng.normal(0.0, params.lateral_scatter_m)
            ids = (len(grown.stalks), plant, row)
            # A clump plant still draws the plant it replaces from the field's stream, so the
            # other plants stay where they were.
            new = organs.plant(params, rng, extra, ground, (x, py), ids, max_height_m, leaf_scale)
            if clump:
                new, spec = hard_cases.clump(
                    params, r_clump, ground, view, (x, py), ids, max_height_m, leaf_scale
                )
                clumps.append(spec)
            grown.stalks += new.stalks
            grown.leaves += new.leaves
            grown.sheaths += new.sheaths
            grown.vines += new.vines
            plant += 1
            x += rng.uniform(params.plant_spacing_min_m, params.plant_spacing_max_m)
    leaves = grown.leaves
    leaves += organs.weeds(params, extra, ground, x_range_m, (params.robot_clearance_m, y_range[1]))
    leaves += hard_cases.standing_leaves(params, r_standing, ground, view, grown.stalks)
    hiding, hidden = hidden_stalks.hide_stalks(
        params, r_hidden, ground, view, grown.stalks, max_height_m
    )
    leaves += hiding
    return FieldGeometry(
        grown.stalks,
        _clear_band(leaves, params.robot_clearance_m),
        grown.vines,
        ground,
        x_range_m,
        y_range,
        grown.sheaths,
        clumps,
        hidden,
    )


def _clear_band(leaves: list[LeafSpec], clearance_m: float) -> list[LeafSpec]:
    """The row runs at row_y_m from the cameras' line y = 0. Blades reaching into the robot's
    band end before it, with a pointed tip (flattening them against it would make bright
    vertical sheets no real row has)."""
    pushed = []
    for leaf in leaves:
        edge = 0.5 * leaf.widths * np.abs(leaf.sides[:, 1])
        inside = leaf.centers[:, 1] < clearance_m + edge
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
    return pushed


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
