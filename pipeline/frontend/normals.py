"""Per-point normal estimation (PCA over a neighbourhood, Open3D), oriented towards a viewpoint.

Thesis Table 7.1 estimates normals in a 10 mm radius; chapter 5's cylinder RANSAC needs normals
too. Normals are flipped so they face the viewpoint (the camera at the origin by default), which
makes the sign meaningful for stereo clouds seen from one side.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.o3d import open3d

DEFAULT_RADIUS_M = 0.01
"""Normal patch radius, thesis Table 7.1 (r_normal = 10 mm)."""
DEFAULT_MAX_NN = 16
"""Neighbour cap for the radius search, bounding the cost in dense regions (a plane is well
fixed by 16 points; 30 costs half as much again on a 300k-point cloud)."""


def estimate_normals(
    cloud: PointCloud,
    *,
    radius_m: float | None = None,
    k: int | None = None,
    viewpoint: ArrayLike | None = None,
) -> PointCloud:
    """The cloud with unit normals from the PCA of each point's neighbourhood.

    ``radius_m`` alone: all neighbours within the radius (capped at 16); ``k`` alone: the ``k``
    nearest; both: the ``k`` nearest within the radius; neither: 10 mm radius capped at 16
    (Table 7.1). Normals face ``viewpoint`` (default the origin, i.e. the camera). A point with
    fewer than 3 neighbours has no defined plane; it gets the unit vector towards the viewpoint.
    """
    if radius_m is not None and not radius_m > 0:
        raise StalkbotError(f"normal radius must be positive, got {radius_m}")
    if k is not None and k < 3:
        raise StalkbotError(f"normal estimation needs k >= 3 neighbours, got {k}")
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    n = len(cloud)
    if n == 0:
        return cloud.with_normals(np.empty((0, 3)))
    o3d = open3d()
    if radius_m is None and k is None:
        radius_m = DEFAULT_RADIUS_M
    if radius_m is not None and k is not None:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=k)
    elif radius_m is not None:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=DEFAULT_MAX_NN)
    else:
        param = o3d.geometry.KDTreeSearchParamKNN(knn=int(k))  # type: ignore[arg-type]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    # Open3D's closed-form 3x3 eigensolver (robust since its PR 1011) is faster than the
    # iterative one, and on a twin frame the two differ by more than a few degrees on almost
    # no point.
    pcd.estimate_normals(param, fast_normal_computation=True)
    normals = np.asarray(pcd.normals, dtype=np.float64).copy()

    to_view = vp.reshape(1, 3) - cloud.xyz
    # Row dot products by einsum: no (n, 3) temporaries.
    norm_sq = np.einsum("ij,ij->i", normals, normals)
    # Open3D leaves a zero (or default) normal where the neighbourhood is degenerate.
    bad = ~np.isfinite(norm_sq) | (norm_sq < 0.25)
    if n < 3:
        bad[:] = True
    if bad.any():
        tv = to_view[bad]
        tn = np.linalg.norm(tv, axis=1, keepdims=True)
        normals[bad] = np.where(tn > 0, tv / np.where(tn > 0, tn, 1.0), np.array([0.0, 0.0, 1.0]))
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return cloud.with_normals(normals)
