"""Ray-cast rendering of the twin field with Open3D's CPU RaycastingScene.

One ray per pixel centre (OpenCV pinhole, pixel centres at integer coordinates) gives, per
pixel, the hit triangle, the z-depth along the optical axis (the truth depth) and the label.
The image is Lambertian shading from the flash beside the lenses, with 1/d^2 fall-off and a
beam that dims off-axis (the flash dominates, as in thesis 6.1.1 and 7.2), plus daylight from
above that reaches into the row (strongest on upward-facing surfaces, so the ground stays
brown rather than black) and a little uniform ambient light, times the triangle's albedo tint
and its procedural texture (:mod:`pipeline.twin.texture`). Normals are interpolated from the
vertices so tubes look round. :func:`sensor` then adds optical blur, sensor noise and 8-bit
quantisation. Everything is vectorised over pixels, in row chunks to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.o3d import open3d
from pipeline.twin.mesh import FieldMesh
from pipeline.twin.params import RenderParams
from pipeline.twin.texture import texture

o3d = open3d()  # ray casting; loaded without its web viewer (pipeline/o3d.py)

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_CHUNK_RAYS = 1 << 17  # small chunks stay in cache and off the kernel's page-fault path
_INVALID = np.uint32(0xFFFFFFFF)


@dataclass(frozen=True)
class View:
    """A rendered view before the sensor: linear RGB in [0, 1], z-depth (NaN: nothing within
    range), labels (int32 codes of :mod:`pipeline.twin.labels`)."""

    rgb: F32
    depth: F32
    labels: NDArray[np.int32]


def corner_attributes(mesh: FieldMesh) -> F32:
    """Per-triangle corner attributes (normal, st) as (a, b - a, c - a), stacked (3, T, 5):
    a hit gathers three contiguous rows and interpolates with two multiply-adds (the
    differences are the ones a + u (b - a) + v (c - a) would take per hit)."""
    tri = mesh.triangles
    corners = np.concatenate([mesh.normals[tri], mesh.st[tri]], axis=2)
    a = corners[:, 0]
    return np.stack([a, corners[:, 1] - a, corners[:, 2] - a])


class Scene:
    """A :class:`FieldMesh` loaded into an Open3D ray-casting scene. ``corners``: the mesh's
    :func:`corner_attributes` if already at hand (a selection of a bigger mesh's)."""

    def __init__(self, mesh: FieldMesh, nthreads: int = 0, corners: F32 | None = None) -> None:
        self.mesh = mesh
        self.nthreads = nthreads
        self.corners = corner_attributes(mesh) if corners is None else corners
        self._rc = o3d.t.geometry.RaycastingScene()
        if len(mesh.triangles):
            self._rc.add_triangles(
                o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
            )
            # Open3D builds the BVH on the first cast without a lock; build it here, on the
            # constructing thread, so views rendered on several threads never race for it.
            self._rc.cast_rays(
                o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)), nthreads=1
            )

    def cast(self, rays: F32) -> tuple[F32, NDArray[np.int64], F32]:
        """For (N, 6) float32 rays (origin, direction): t (inf: miss; hit = origin + t * dir),
        triangle index (-1: miss), barycentric uv."""
        if not len(self.mesh.triangles):
            n = len(rays)
            return np.full(n, np.inf, np.float32), np.full(n, -1), np.zeros((n, 2), np.float32)
        out = self._rc.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        tri = np.where(prim == _INVALID, -1, prim.astype(np.int64))
        return t, tri, out["primitive_uvs"].numpy()


def _interp(corners: F32, tr: NDArray[np.int64], uv: F32) -> F32:
    """Barycentric interpolation at hits on triangles ``tr`` of (3, T, k) corner values
    (a, b - a, c - a): a + u (b - a) + v (c - a), Open3D's convention p = (1-u-v) a + u b + v c."""
    a, du, dv = corners.take(tr, axis=1)
    # u and v repeated across the k columns: multiplying by an (N, 1) column broadcasts
    # through numpy's buffered iterator, slower than the copy.
    k = corners.shape[2]
    du *= np.repeat(uv[:, :1], k, axis=1)
    du += a
    dv *= np.repeat(uv[:, 1:2], k, axis=1)
    du += dv
    return du


def _dot(a: F32, b: F32) -> F32:
    """Dot products of 3-vectors given as (3, N) component rows, summed x, y, z in that
    order (the values einsum("ij,ij->i") gives on (N, 3) rows)."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _shade(
    scene: Scene,
    tr: NDArray[np.int64],
    t: F32,
    uv: F32,
    d: F32,
    origin: F32,
    light: F32,
    fx: float,
    nominal_distance_m: float,
    params: RenderParams,
) -> F32:
    """Linear RGB (N, 3) of hits on triangles ``tr`` at ray parameters ``t`` along
    directions ``d`` (3, N).

    3-vectors are handled one component row at a time: numpy runs an (N, 3) array against
    an (N, 1) one as N three-element loops, several times slower."""
    attr = _interp(scene.corners, tr, uv)
    n = attr[:, :3].T
    norm = np.maximum(np.sqrt(_dot(n, n)), 1e-12)
    for k in range(3):
        n[k] /= norm
    origin_to_light = light - origin
    to_light = np.stack([origin_to_light[k] - t * d[k] for k in range(3)])
    dist = np.sqrt(_dot(to_light, to_light))
    cos = np.abs(_dot(n, to_light)) / np.maximum(dist, 1e-9)
    n_dot_d = _dot(n, d)
    dlen = np.sqrt(_dot(d, d))
    # Pixel footprint on the surface, for band-limiting the texture.
    footprint = t * dlen / (fx * np.maximum(np.abs(n_dot_d) / dlen, 0.2))
    tex = texture(scene.mesh.materials.take(tr), attr[:, 3:], footprint)
    # The side of the surface the camera sees: flip normals facing away from the ray.
    up = np.where(n_dot_d > 0, -n[2], n[2])
    light_level = (
        params.ambient
        + params.sky * (0.5 + 0.5 * up)
        + params.flash_gain
        * cos
        * (nominal_distance_m / dist) ** 2
        # |d| = 1 / cos(off-axis angle), as d has unit z in the camera frame.
        * dlen ** (-params.flash_beam_power)
    )
    rgb = scene.mesh.tints.take(tr, axis=0)
    level = tex * light_level
    for k in range(3):
        rgb[:, k] *= level
    return rgb


def render_view(
    scene: Scene,
    K: F64,
    width: int,
    height: int,
    T_world_camera: F64,
    light_world: F64,
    nominal_distance_m: float,
    max_range_m: float,
    params: RenderParams,
) -> View:
    """Render one pinhole view: shaded colour, truth z-depth and labels per pixel."""
    R = np.asarray(T_world_camera, dtype=np.float64)[:3, :3]
    origin = np.asarray(T_world_camera, dtype=np.float32)[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rgb = np.full((height * width, 3), params.background, np.float32)
    depth = np.full(height * width, np.nan, np.float32)
    lab = np.zeros(height * width, np.int32)
    rows_per_chunk = max(1, _CHUNK_RAYS // width)
    us = ((np.arange(width) - cx) / fx).astype(np.float32)
    light = np.asarray(light_world, dtype=np.float32)
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        vs = ((np.arange(r0, r1) - cy) / fy).astype(np.float32)
        # Direction = R @ (u, v, 1): camera z component 1, so t is the z-depth. Written
        # component by component (a thin matmul is slow in numpy), kept as rows for shading.
        dirs = np.empty((3, r1 - r0, width), np.float32)
        for k in range(3):
            dirs[k] = R[k, 0] * us[None, :] + (R[k, 1] * vs + R[k, 2])[:, None]
        dirs = dirs.reshape(3, -1)
        rays = np.empty((dirs.shape[1], 6), np.float32)
        for k in range(3):
            rays[:, k] = origin[k]
            rays[:, 3 + k] = dirs[k]
        t, tri, uv = scene.cast(rays)
        idx = np.nonzero((tri >= 0) & (t <= max_range_m))[0]
        if not len(idx):
            continue
        # take, not fancy indexing: several times faster on these row gathers.
        tr, th = tri.take(idx), t.take(idx)
        out = r0 * width + idx
        lab[out] = scene.mesh.labels.take(tr)
        depth[out] = th
        shaded = _shade(
            scene,
            tr,
            th,
            uv.take(idx, axis=0),
            dirs.take(idx, axis=1),
            origin,
            light,
            fx,
            nominal_distance_m,
            params,
        )
        # Channel by channel: assigning (N, 3) rows through an index runs row by row.
        for k in range(3):
            rgb[out, k] = shaded[:, k]
    return View(
        rgb.reshape(height, width, 3), depth.reshape(height, width), lab.reshape(height, width)
    )


def sensor_noise(
    height: int, width: int, params: RenderParams, rng: np.random.Generator, grayscale: bool
) -> F32 | None:
    """The sensor noise :func:`sensor` adds to a height x width view, in 8-bit levels (None
    without noise). Drawn apart from the image so the caller can keep draws in a fixed order
    while images are made on other threads."""
    if params.noise_sd <= 0:
        return None
    noise = rng.standard_normal((height, width, 1 if grayscale else 3), dtype=np.float32)
    noise *= np.float32(params.noise_sd)
    return noise


def sensor(rgb: F32, params: RenderParams, noise: F32 | None, grayscale: bool) -> NDArray[np.uint8]:
    """Roll off highlights, blur, add ``noise`` (from :func:`sensor_noise`, which this
    overwrites) and quantise a linear view to an 8-bit RGB (H, W, 3) or grey (H, W) image."""
    if grayscale:
        img = (0.299 * rgb[:, :, 0] + 0.587 * rgb[:, :, 1] + 0.114 * rgb[:, :, 2])[:, :, None]
    else:
        img = rgb.copy()
    # Leaves close to the flash would clip to flat white; a soft knee keeps some texture.
    k = np.float32(params.knee)
    over = img > k
    img[over] = k + (1 - k) * (1 - np.exp(-(img[over] - k) / (1 - k)))
    img *= 255.0
    if params.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), params.blur_sigma_px)
        if img.ndim == 2:
            img = img[:, :, None]
    if noise is not None:
        noise += img
        img = noise
    np.rint(img, out=img)
    np.clip(img, 0, 255, out=img)
    out = img.astype(np.uint8)
    return out[:, :, 0] if grayscale else out


def shrink(image: NDArray[np.generic], factor: int) -> NDArray[np.generic]:
    """Area-average ``image`` down ``factor`` times (cropping to a multiple of it first)."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    crop = image[: h * factor, : w * factor]
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
