"""Stitching N clouds into one by chained frame-to-frame ICP (thesis 6.1.2 and 7.3).

Each frame ``i`` is registered onto frame ``i - 1`` with Open3D's point-to-plane ICP on
voxel-downsampled copies, coarse to fine: the thesis's 3 cm voxels and 0.15 m maximum
correspondence distance (6.1.2) first, then finer stages to reach millimetres. The start is the
relative odometry pose when wheel odometry is given (7.3: fewer local minima, 10 s -> 3.2 s),
identity otherwise, refined by a translation search (see :class:`StitchParams`). A pair whose
final fit is poor, or that ICP moved far from its odometry, is refused with a
:class:`StalkbotError` rather than yielding a silently wrong cloud.

Poses are ``T_world_camera`` 4x4 matrices (SPEC 2). The stitched cloud is in the frame of the
first camera; the returned poses are the first odometry pose (identity without odometry)
composed with the ICP chain.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.cloud import PointCloud, atomic_write
from pipeline.errors import InputFileError, StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, check, report


class IcpStage(BaseModel):
    """One ICP pass: voxel size of the downsampled copies, correspondence cut-off, and the scale
    of the Tukey robust kernel (None: plain least squares)."""

    model_config = ConfigDict(extra="forbid")

    voxel_m: float = Field(gt=0.0)
    max_correspondence_m: float = Field(gt=0.0)
    max_iterations: int = Field(30, ge=1, le=1000)
    tukey_m: float | None = Field(None, gt=0.0)


class StitchParams(BaseModel):
    """ICP stitching settings.

    The first stage is the thesis's (6.1.2): 3 cm voxels, 0.15 m maximum correspondence
    distance. The rest is ours (the thesis reports no stitching accuracy): a finer 1.5 cm stage
    to reach millimetres, and a Tukey robust kernel in both, because near leaves seen from two
    positions overlap only in part and pull plain least squares centimetres off.
    ``normal_radius_factor`` times the voxel is the radius for the point-to-plane normals (at
    most ``normal_max_nn`` neighbours: on a voxel grid a dozen already fix the plane).

    Without odometry each pair starts from identity, then (unless ``translation_search_m`` is 0)
    the translation within that range that best overlaps the two clouds' ``search_voxel_m``
    occupancy grids (FFT correlation) is taken as the start: leaves slide along themselves, so
    ICP alone stays in the identity's local minimum once frames are 10 cm apart.

    A pair is refused when its final fitness (share of source points with a correspondence) is
    below ``min_fitness``, its inlier RMSE is above ``max_rmse_m``, or, with odometry, ICP
    moved it more than ``max_odometry_correction_m`` / ``max_odometry_correction_rad`` from the
    odometry's relative pose (a sign that it slid into a wrong minimum).
    """

    model_config = ConfigDict(extra="forbid")

    stages: list[IcpStage] = Field(
        default_factory=lambda: [
            IcpStage(voxel_m=0.03, max_correspondence_m=0.15, tukey_m=0.05),
            IcpStage(voxel_m=0.015, max_correspondence_m=0.03, tukey_m=0.01),
        ]
    )
    normal_radius_factor: float = Field(2.0, gt=1.0)
    normal_max_nn: int = Field(12, ge=3, le=100)
    relative_fitness: float = Field(1e-6, gt=0.0)
    relative_rmse: float = Field(1e-6, gt=0.0)
    translation_search_m: float = Field(0.3, ge=0.0, le=5.0)
    search_voxel_m: float = Field(0.02, gt=0.0)
    min_fitness: float = Field(0.15, ge=0.0, le=1.0)
    max_rmse_m: float = Field(0.02, gt=0.0)
    max_odometry_correction_m: float = Field(0.1, gt=0.0)
    max_odometry_correction_rad: float = Field(0.1, gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> StitchParams:
        if not self.stages:
            raise ValueError("stitching needs at least one ICP stage")
        return self


class PairFit(BaseModel):
    """ICP outcome of frame ``index`` registered onto frame ``index - 1``."""

    index: int
    fitness: float
    rmse_m: float
    transform: list[list[float]]  # T_{index-1, index}


class StitchResult(BaseModel):
    """The stitched cloud (first camera's frame), world poses, and per-pair fits."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    cloud: PointCloud
    poses: list[list[list[float]]]  # T_world_camera per frame
    pairs: list[PairFit]

    def pose_arrays(self) -> NDArray[np.float64]:
        return np.asarray(self.poses, dtype=np.float64)


def transform_cloud(cloud: PointCloud, t: NDArray[np.float64]) -> PointCloud:
    """``cloud.transformed(t)`` via einsum: OpenBLAS's threaded N x 3 @ 3 x 3 product is ten
    times slower than this when the cores are busy."""
    r = t[:3, :3]
    xyz = np.einsum("ij,kj->ik", cloud.xyz, r) + t[:3, 3]
    normals = None if cloud.normals is None else np.einsum("ij,kj->ik", cloud.normals, r)
    return PointCloud(xyz, cloud.rgb, normals)


def check_rigid(t: ArrayLike, name: str = "pose", tol: float = 1e-4) -> NDArray[np.float64]:
    """``t`` as a 4x4 float array, or a clear error if it is not a rigid transform."""
    m = np.asarray(t, dtype=np.float64)
    if m.shape != (4, 4):
        raise StalkbotError(f"{name} must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise StalkbotError(f"{name} has NaN or infinite entries")
    r = m[:3, :3]
    if (
        not np.allclose(m[3], [0, 0, 0, 1], atol=tol)
        or not np.allclose(r.T @ r, np.eye(3), atol=tol)
        or np.linalg.det(r) < 0
    ):
        raise StalkbotError(
            f"{name} is not a rigid transform (its 3x3 part must be a rotation and its last row "
            "0 0 0 1)"
        )
    return m


def read_poses(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """A POSES.json: a list of 4x4 row-major ``T_world_camera`` matrices, checked rigid."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(p, "no such poses file")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputFileError(p, f"not valid JSON ({exc})") from exc
    if not isinstance(data, list) or not data:
        raise InputFileError(p, "expected a non-empty JSON list of 4x4 matrices")
    try:
        return np.stack([check_rigid(m, f"pose {i}") for i, m in enumerate(data)])
    except (StalkbotError, ValueError, TypeError) as exc:
        raise InputFileError(p, str(exc)) from exc


def write_poses(poses: ArrayLike, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    with atomic_write(p) as f:
        f.write(json.dumps(np.asarray(poses, dtype=np.float64).tolist(), indent=1).encode())
    return p


def _prepare(cloud: PointCloud, params: StitchParams) -> list[object]:
    """Per stage, an Open3D copy downsampled to the stage's voxel, with normals."""
    import open3d as o3d

    full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    # Downsample finest first and each coarser grid from the finer copy: far fewer points to
    # bin than going back to the full cloud every time.
    order = sorted(range(len(params.stages)), key=lambda s: params.stages[s].voxel_m)
    out: list[object] = [None] * len(order)
    src = full
    for s in order:
        stage = params.stages[s]
        down = src.voxel_down_sample(stage.voxel_m)
        src = down
        down.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(
                radius=stage.voxel_m * params.normal_radius_factor, max_nn=params.normal_max_nn
            )
        )
        out[s] = down
    return out


def register_pair(
    source: list[object], target: list[object], init: NDArray[np.float64], params: StitchParams
) -> tuple[NDArray[np.float64], float, float]:
    """Coarse-to-fine point-to-plane ICP of prepared ``source`` onto ``target``:
    (T_target_source, fitness, inlier RMSE) of the last stage."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t = init.copy()
    fitness, rmse = 0.0, float("inf")
    for stage, src, tgt in zip(params.stages, source, target, strict=True):
        crit = reg.ICPConvergenceCriteria(
            relative_fitness=params.relative_fitness,
            relative_rmse=params.relative_rmse,
            max_iteration=stage.max_iterations,
        )
        est = (
            reg.TransformationEstimationPointToPlane()
            if stage.tukey_m is None
            else reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=stage.tukey_m))
        )
        res = reg.registration_icp(src, tgt, stage.max_correspondence_m, t, est, crit)
        t = np.asarray(res.transformation, dtype=np.float64).copy()
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    return t, fitness, rmse


def search_translation(
    source: NDArray[np.float64],
    target: NDArray[np.float64],
    range_m: float,
    voxel_m: float,
    max_cells: int = 16_000_000,
) -> NDArray[np.float64]:
    """The shift (3,) within ``range_m`` per axis that best overlaps the occupancy grids of
    ``source + shift`` and ``target``, by FFT cross-correlation."""
    from scipy import fft

    lo = np.minimum(source.min(axis=0), target.min(axis=0)) - range_m
    hi = np.maximum(source.max(axis=0), target.max(axis=0)) + range_m
    # Coarsen the grid rather than exhaust memory on clouds with a far background.
    voxel = max(voxel_m, float(np.cbrt(np.prod(hi - lo) / max_cells)))
    dims = [fft.next_fast_len(int(np.ceil(e / voxel)) + 1, real=True) for e in hi - lo]

    def grid(x: NDArray[np.float64]) -> NDArray[np.float32]:
        g = np.zeros(dims, np.float32)
        i = np.floor((x - lo) / voxel).astype(np.intp)
        g[i[:, 0], i[:, 1], i[:, 2]] = 1.0
        return g

    corr = fft.irfftn(
        fft.rfftn(grid(target), workers=-1) * np.conj(fft.rfftn(grid(source), workers=-1)),
        s=dims,
        workers=-1,
    )
    r = int(range_m / voxel)
    axes = [np.r_[0 : r + 1, d - r : d] for d in dims]
    sub = corr[np.ix_(*axes)]
    best = np.unravel_index(int(np.argmax(sub)), sub.shape)
    cells = np.array([axes[a][best[a]] for a in range(3)])
    cells = np.where(cells > np.array(dims) // 2, cells - np.array(dims), cells)
    return cells * voxel


def _rotation_angle(r: NDArray[np.float64]) -> float:
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def stitch_clouds(
    clouds: Sequence[PointCloud],
    odometry: ArrayLike | None = None,
    params: StitchParams | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> StitchResult:
    """Stitch ``clouds`` (each in its own camera frame) by chained ICP; see the module doc.

    ``odometry``: one ``T_world_camera`` per cloud used to start each pair's ICP.
    """
    params = params or StitchParams()
    n = len(clouds)
    if n == 0:
        raise StalkbotError("stitching needs at least one cloud")
    odo: NDArray[np.float64] | None = None
    if odometry is not None:
        odo = np.asarray(odometry, dtype=np.float64)
        if odo.ndim != 3 or odo.shape[0] != n:
            count = odo.shape[0] if odo.ndim == 3 else "malformed"
            raise StalkbotError(f"got {n} clouds but {count} odometry poses; give one per cloud")
        odo = np.stack([check_rigid(m, f"odometry pose {i}") for i, m in enumerate(odo)])
    for i, c in enumerate(clouds):
        if len(c) < 3:
            raise StalkbotError(f"cloud {i} has {len(c)} points; ICP needs at least 3")
    check(cancel)
    first = np.eye(4) if odo is None else odo[0]
    chain = [np.eye(4)]
    pairs: list[PairFit] = []
    prev = _prepare(clouds[0], params)
    for i in range(1, n):
        check(cancel)
        report(progress, (i - 1) / max(1, n - 1), f"registering cloud {i + 1} of {n}")
        cur = _prepare(clouds[i], params)
        init = np.eye(4)
        if odo is not None:
            init = np.linalg.inv(odo[i - 1]) @ odo[i]
        elif params.translation_search_m > 0:
            init[:3, 3] = search_translation(
                clouds[i].xyz, clouds[i - 1].xyz, params.translation_search_m,
                params.search_voxel_m,
            )  # fmt: skip
        t, fitness, rmse = register_pair(cur, prev, init, params)
        where = f"ICP of cloud {i} onto cloud {i - 1}"
        if fitness < params.min_fitness or rmse > params.max_rmse_m:
            raise StalkbotError(
                f"{where} did not converge: fitness {fitness:.3f} (need >= "
                f"{params.min_fitness}), RMSE {rmse * 1000:.1f} mm (need <= "
                f"{params.max_rmse_m * 1000:.1f} mm); the clouds may not overlap enough"
                + (" - try giving odometry" if odo is None else " - check the odometry")
            )
        if odo is not None:
            fix = np.linalg.inv(init) @ t
            moved, turned = float(np.linalg.norm(fix[:3, 3])), _rotation_angle(fix[:3, :3])
            if (
                moved > params.max_odometry_correction_m
                or turned > params.max_odometry_correction_rad
            ):
                raise StalkbotError(
                    f"{where} did not converge near the odometry: it moved the cloud "
                    f"{moved * 1000:.0f} mm / {np.degrees(turned):.1f} deg (limits "
                    f"{params.max_odometry_correction_m * 1000:.0f} mm / "
                    f"{np.degrees(params.max_odometry_correction_rad):.1f} deg); check the "
                    "odometry poses and their order"
                )
        pairs.append(PairFit(index=i, fitness=fitness, rmse_m=rmse, transform=t.tolist()))
        chain.append(chain[-1] @ t)
        prev = cur
    check(cancel)
    merged = PointCloud.concatenate(
        [transform_cloud(c, t) for c, t in zip(clouds, chain, strict=True)]
    )
    report(progress, 1.0, "stitched")
    return StitchResult(cloud=merged, poses=[(first @ t).tolist() for t in chain], pairs=pairs)
