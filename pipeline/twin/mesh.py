"""Triangle-mesh primitives for the twin field: tubes (stalks, vines), strips (leaves), a grid.

Every primitive carries what the renderer needs per vertex (position, unit normal, surface
texture coordinates ``st`` in metres) and per triangle (label, material, colour tint). A
:class:`MeshBuilder` collects primitives and concatenates them into one :class:`FieldMesh`,
the single triangle soup the ray caster sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


class Material(IntEnum):
    """Which procedural texture a triangle gets (pipeline.twin.render)."""

    SOIL = 0
    STALK = 1
    LEAF = 2
    DEAD_LEAF = 3
    VINE = 4


@dataclass(frozen=True)
class FieldMesh:
    """One triangle soup with per-vertex and per-triangle attributes (all row-aligned)."""

    vertices: F32  # (V, 3) world metres
    normals: F32  # (V, 3) unit
    st: F32  # (V, 2) surface coordinates in metres (along, across)
    triangles: NDArray[np.int32]  # (T, 3)
    labels: NDArray[np.int32]  # (T,) label code (pipeline.twin.labels)
    materials: NDArray[np.uint8]  # (T,) Material
    tints: F32  # (T, 3) albedo, linear RGB in [0, 1]

    def select(self, keep: NDArray[np.bool_]) -> FieldMesh:
        """The triangles where ``keep`` holds (vertices kept whole; unused ones are harmless)."""
        return FieldMesh(
            self.vertices,
            self.normals,
            self.st,
            self.triangles[keep],
            self.labels[keep],
            self.materials[keep],
            self.tints[keep],
        )


@dataclass
class MeshBuilder:
    """Accumulates primitives; :meth:`build` concatenates them."""

    _v: list[F64] = field(default_factory=list)
    _n: list[F64] = field(default_factory=list)
    _st: list[F64] = field(default_factory=list)
    _t: list[NDArray[np.int64]] = field(default_factory=list)
    _lab: list[NDArray[np.int32]] = field(default_factory=list)
    _mat: list[NDArray[np.uint8]] = field(default_factory=list)
    _tint: list[F64] = field(default_factory=list)
    _count: int = 0

    def add(
        self,
        vertices: F64,
        normals: F64,
        st: F64,
        triangles: NDArray[np.int64],
        label: int,
        material: int,
        tint: F64 | tuple[float, float, float],
    ) -> None:
        n_tri = len(triangles)
        self._v.append(vertices)
        self._n.append(normals)
        self._st.append(st)
        self._t.append(triangles + self._count)
        self._lab.append(np.full(n_tri, label, dtype=np.int32))
        self._mat.append(np.full(n_tri, material, dtype=np.uint8))
        self._tint.append(np.broadcast_to(np.asarray(tint, dtype=np.float64), (n_tri, 3)))
        self._count += len(vertices)

    def build(self) -> FieldMesh:
        if not self._v:
            empty = np.empty((0, 3), dtype=np.float32)
            return FieldMesh(
                empty,
                empty,
                np.empty((0, 2), np.float32),
                np.empty((0, 3), np.int32),
                np.empty(0, np.int32),
                np.empty(0, np.uint8),
                empty,
            )
        return FieldMesh(
            np.concatenate(self._v).astype(np.float32),
            np.concatenate(self._n).astype(np.float32),
            np.concatenate(self._st).astype(np.float32),
            np.concatenate(self._t).astype(np.int32),
            np.concatenate(self._lab),
            np.concatenate(self._mat),
            np.concatenate(self._tint).astype(np.float32),
        )


def _unit(v: F64) -> F64:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _grid_triangles(rows: int, cols: int, wrap: bool) -> NDArray[np.int64]:
    """Triangles of a rows x cols vertex grid (row-major); ``wrap`` closes the columns."""
    r = np.arange(rows - 1)[:, None]
    c = np.arange(cols if wrap else cols - 1)[None, :]
    c1 = (c + 1) % cols
    a, b = r * cols + c, r * cols + c1
    d, e = (r + 1) * cols + c, (r + 1) * cols + c1
    tri = np.stack([np.stack([a, d, b], -1), np.stack([b, d, e], -1)], axis=2)
    return tri.reshape(-1, 3).astype(np.int64)


def tube(centers: F64, radii: F64, sides: int) -> tuple[F64, F64, F64, NDArray[np.int64]]:
    """A tube along the polyline ``centers`` (n, 3) with per-station ``radii`` (n,).

    Frames are parallel-transported along the line so the tube never twists. ``st`` is (arc
    length along the centre line, arc length around the circumference), both metres. Ends are
    left open (stalk bases sit below the ground; tops are above the view).
    """
    centers = np.asarray(centers, dtype=np.float64)
    tang = np.gradient(centers, axis=0)
    tang = _unit(tang)
    ref = np.array([1.0, 0.0, 0.0]) if abs(tang[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u0 = _unit(np.cross(tang[0], ref))
    us = np.empty_like(centers)
    us[0] = u0
    for i in range(1, len(centers)):
        u = us[i - 1] - np.dot(us[i - 1], tang[i]) * tang[i]
        us[i] = u / max(np.linalg.norm(u), 1e-12)
    vs = np.cross(tang, us)
    ang = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ca, sa = np.cos(ang), np.sin(ang)
    radial = ca[None, :, None] * us[:, None, :] + sa[None, :, None] * vs[:, None, :]
    verts = centers[:, None, :] + radii[:, None, None] * radial
    seg = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    st = np.stack(
        [np.broadcast_to(along[:, None], (len(centers), sides)), ang[None, :] * radii[:, None]],
        axis=-1,
    )
    tri = _grid_triangles(len(centers), sides, wrap=True)
    return verts.reshape(-1, 3), radial.reshape(-1, 3), st.reshape(-1, 2), tri


def strip(
    centers: F64, sides: F64, widths: F64, fold_m: F64
) -> tuple[F64, F64, F64, NDArray[np.int64]]:
    """A leaf blade: three vertices across each station (edge, midrib, edge).

    ``sides`` (n, 3) are unit vectors across the blade, ``widths`` (n,) full widths, ``fold_m``
    (n,) how far the midrib stands out of the plane of the edges (the blade's V-fold). ``st`` is
    (arc length along the midrib, signed distance across it), metres.
    """
    centers = np.asarray(centers, dtype=np.float64)
    tang = _unit(np.gradient(centers, axis=0))
    normal = _unit(np.cross(tang, sides))
    half = 0.5 * widths[:, None]
    mid = centers + fold_m[:, None] * normal
    verts = np.stack([centers - half * sides, mid, centers + half * sides], axis=1)
    normals = np.broadcast_to(normal[:, None, :], verts.shape)
    seg = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    across = np.stack([-0.5 * widths, np.zeros_like(widths), 0.5 * widths], axis=1)
    st = np.stack([np.broadcast_to(along[:, None], across.shape), across], axis=-1)
    tri = _grid_triangles(len(centers), 3, wrap=False)
    return verts.reshape(-1, 3), normals.reshape(-1, 3), st.reshape(-1, 2), tri


def heightfield(xs: F64, ys: F64, z: F64) -> tuple[F64, F64, F64, NDArray[np.int64]]:
    """A grid surface z[i, j] over xs[j], ys[i]; normals from the height gradient, st = (x, y)."""
    gx, gy = np.meshgrid(xs, ys)
    dzdy, dzdx = np.gradient(z, ys, xs)
    normals = _unit(np.stack([-dzdx, -dzdy, np.ones_like(z)], axis=-1))
    verts = np.stack([gx, gy, z], axis=-1)
    st = np.stack([gx, gy], axis=-1)
    tri = _grid_triangles(len(ys), len(xs), wrap=False)
    return verts.reshape(-1, 3), normals.reshape(-1, 3), st.reshape(-1, 2), tri
