"""Stitching N clouds into one by chained frame-to-frame ICP (thesis 6.1.2 and 7.3), made to hold
on real stereo noise.

Each frame ``i`` is registered onto frame ``i - 1`` (:mod:`pipeline.frontend.icp` does the
work). Before matching, each frame is filtered: points outside a depth range and dark points
(all channels below RGB 15, thesis 6.1.2) go, the rest are binned into voxel centroids, voxels
holding far fewer points than a typical point's voxel go (a mismatched stereo pixel lands
alone in empty space, a surface fills its voxels), and statistical outliers among the centroids
go (6.1.2). ICP then runs coarse to fine: point-to-plane, with a Tukey kernel whose scale is
measured on the pair before each stage (a robust sigma of the point-to-plane residuals at the
current estimate), so it follows the clouds' own noise rather than a fixed gate. The first
stage is the thesis's 3 cm voxels and 0.15 m correspondences (6.1.2).

Each pair starts from the relative odometry pose when wheel odometry is given (7.3: fewer local
minima, and faster), otherwise from identity refined by a translation search. A pair is then
judged by whether ICP improved on that start: its robust fitness at the finest scale (share of
points with a correspondence whose point-to-plane residual is within the finest kernel) must
beat the start's, and with odometry ICP must not have moved the pair further than odometry
plausibly errs. Otherwise the pair keeps its start, and its :class:`PairFit` says so and why;
a poor pair never raises. Bad input raises :class:`StalkbotError` (see
:func:`register_clouds`).

Poses are ``T_world_camera`` 4x4 matrices (SPEC 2). The stitched cloud holds every input point
(the filters only pick what ICP matches), in the frame of the first camera; the returned poses
are the first odometry pose (identity without odometry) composed with the pair chain.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cloud import PointCloud, atomic_write
from pipeline.errors import InputFileError, StalkbotError
from pipeline.frontend.icp import (
    PreparedFrame,
    kernel_m,
    prepare_frame,
    register_pair,
    residuals_m,
    robust_fitness,
    search_translation,
)
from pipeline.frontend.params import StitchParams
from pipeline.progress import CancelToken, ProgressCallback, check, report

F64 = NDArray[np.float64]


Start = Literal["odometry", "identity", "translation search"]


class PairFit(BaseModel):
    """How frame ``index`` was registered onto frame ``index - 1``.

    ``fitness`` / ``rmse_m`` are ICP's result's robust fitness (:class:`StitchParams`; 1 is a
    perfect fit of every point, 0 no overlap) and point-to-plane RMSE of the residuals within
    ``inlier_m`` at the finest scale, ``start_fitness`` / ``start_rmse_m`` the same for the
    start pose, all with the same ``inlier_m`` (the finest kernel measured at ICP's result;
    ``noise_m`` is the robust sigma it came from); None where nothing was measured (too few
    points or inliers). ``correction_m`` / ``correction_rad`` is ICP's result relative to the
    start. ``accepted``: ICP's result is used; otherwise ``transform`` is the start (``start``).
    ``reason`` says which, and why, in a sentence.
    """

    index: int
    accepted: bool
    reason: str
    start: Start
    fitness: float
    rmse_m: float | None
    start_fitness: float
    start_rmse_m: float | None
    inlier_m: float | None
    noise_m: float | None
    correction_m: float
    correction_rad: float
    points: int = Field(description="the source's centroids at the finest scale")
    transform: list[list[float]]  # T_{index-1, index}, the one used


class StitchResult(BaseModel):
    """The stitched cloud (first camera's frame), world poses, and per-pair reports."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    cloud: PointCloud
    poses: list[list[list[float]]]  # T_world_camera per frame
    pairs: list[PairFit]

    def pose_arrays(self) -> F64:
        return np.asarray(self.poses, dtype=np.float64)

    @property
    def kept_start(self) -> list[int]:
        """Indices of the frames whose pair kept its start (odometry) instead of ICP's result."""
        return [p.index for p in self.pairs if not p.accepted]


def check_rigid(t: ArrayLike, name: str = "pose", tol: float = 1e-4) -> F64:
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


def read_poses(path: str | os.PathLike[str]) -> F64:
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


def _rotation_angle(r: F64) -> float:
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def fit_pair(
    index: int,
    source: PreparedFrame,
    target: PreparedFrame,
    init: F64,
    start: Start,
    params: StitchParams,
) -> PairFit:
    """Register ``source`` (frame ``index``) onto ``target`` from ``init`` and decide between
    ICP's result and the start (module docstring)."""
    if min(len(source), len(target)) < params.min_points:
        return PairFit(
            index=index, accepted=False, start=start, fitness=0.0, rmse_m=None,
            start_fitness=0.0, start_rmse_m=None, inlier_m=None, noise_m=None, correction_m=0.0,
            correction_rad=0.0, points=0, transform=init.tolist(),
            reason=f"kept the {start} start: too few points to match after filtering "
            f"({len(source)} centroids in frame {index}, {len(target)} in frame {index - 1} at "
            f"the coarsest scale; {params.min_points} needed)",
        )  # fmt: skip
    t, r = register_pair(source, target, init, params)
    s = params.finest
    if s != len(params.stages) - 1:
        r = residuals_m(source, target, s, t, params)
    inlier_m, noise_m = kernel_m(r, params.stages[s], params)
    points = len(source.xyz[s])
    fitness, rmse = robust_fitness(r, points, inlier_m)
    start_fitness, start_rmse = robust_fitness(
        residuals_m(source, target, s, init, params), points, inlier_m
    )
    fix = np.linalg.inv(init) @ t
    moved, turned = float(np.linalg.norm(fix[:3, 3])), _rotation_angle(fix[:3, :3])
    accepted = False
    if fitness == 0.0 and start_fitness == 0.0:
        reason = (
            f"kept the {start} start: the clouds do not overlap (no point within "
            f"{inlier_m * 1000:.1f} mm of the other cloud's surface, before or after ICP)"
        )
    elif start == "odometry" and (
        moved > params.max_odometry_correction_m or turned > params.max_odometry_correction_rad
    ):
        reason = (
            f"kept the odometry start: ICP moved the pair {moved * 1000:.1f} mm / "
            f"{np.degrees(turned):.2f} deg from it, beyond the "
            f"{params.max_odometry_correction_m * 1000:.1f} mm / "
            f"{np.degrees(params.max_odometry_correction_rad):.2f} deg odometry can be off"
        )
    elif fitness > start_fitness:
        accepted = True
        reason = (
            f"ICP improved the fitness from {start_fitness:.3f} to {fitness:.3f}, moving the "
            f"pair {moved * 1000:.1f} mm / {np.degrees(turned):.2f} deg from the {start} start"
        )
    else:
        reason = (
            f"kept the {start} start: ICP's fitness {fitness:.3f} does not beat the start's "
            f"{start_fitness:.3f}"
        )
    return PairFit(
        index=index, accepted=accepted, reason=reason, start=start, fitness=fitness,
        rmse_m=rmse, start_fitness=start_fitness, start_rmse_m=start_rmse, inlier_m=inlier_m,
        noise_m=noise_m, correction_m=moved, correction_rad=turned, points=points,
        transform=(t if accepted else init).tolist(),
    )  # fmt: skip


def register_clouds(
    clouds: Sequence[PointCloud],
    odometry: ArrayLike | None = None,
    params: StitchParams | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> tuple[F64, list[PairFit]]:
    """Each cloud's ``T_world_camera`` (n, 4, 4) by chained ICP (module docstring), and the
    report of each pair. The first pose is the first odometry pose (identity without odometry).

    With odometry, a cloud of fewer than 3 points is placed by its odometry (its pair says so);
    without, it is an error, as are no clouds and odometry of the wrong count or not rigid.
    """
    first, chain, pairs = _register(clouds, odometry, params, progress, cancel)
    return first @ chain, pairs


def _register(
    clouds: Sequence[PointCloud],
    odometry: ArrayLike | None,
    params: StitchParams | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> tuple[F64, F64, list[PairFit]]:
    """(first pose, each cloud's pose in the first cloud's frame, pair reports)."""
    params = params or StitchParams()
    n = len(clouds)
    if n == 0:
        raise StalkbotError("stitching needs at least one cloud")
    odo: F64 | None = None
    if odometry is not None:
        odo = np.asarray(odometry, dtype=np.float64)
        if odo.ndim != 3 or odo.shape[0] != n:
            count = odo.shape[0] if odo.ndim == 3 else "malformed"
            raise StalkbotError(f"got {n} clouds but {count} odometry poses; give one per cloud")
        odo = np.stack([check_rigid(m, f"odometry pose {i}") for i, m in enumerate(odo)])
    else:
        for i, c in enumerate(clouds):
            if len(c) < 3:
                raise StalkbotError(
                    f"cloud {i} has {len(c)} points; ICP needs at least 3 (or give odometry)"
                )
    check(cancel)
    first = np.eye(4) if odo is None else odo[0]
    chain = [np.eye(4)]
    pairs: list[PairFit] = []
    if n == 1:
        return first, np.stack(chain), pairs
    prev = prepare_frame(clouds[0], params)
    for i in range(1, n):
        check(cancel)
        report(progress, (i - 1) / (n - 1), f"registering cloud {i + 1} of {n}")
        cur = prepare_frame(clouds[i], params)
        init = np.eye(4)
        start: Start = "identity"
        if odo is not None:
            init, start = np.linalg.inv(odo[i - 1]) @ odo[i], "odometry"
        elif params.translation_search_m > 0 and min(len(cur), len(prev)) > 0:
            s = params.finest
            init[:3, 3] = search_translation(
                cur.xyz[s], prev.xyz[s], params.translation_search_m, params.search_voxel_m
            )
            start = "translation search"
        pair = fit_pair(i, cur, prev, init, start, params)
        pairs.append(pair)
        chain.append(chain[-1] @ np.asarray(pair.transform))
        prev = cur
    return first, np.stack(chain), pairs


def stitch_clouds(
    clouds: Sequence[PointCloud],
    odometry: ArrayLike | None = None,
    params: StitchParams | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> StitchResult:
    """Stitch ``clouds`` (each in its own camera frame) by chained ICP; see the module doc and
    :func:`register_clouds`.

    ``odometry``: one ``T_world_camera`` per cloud used to start each pair's ICP. Each pair's
    report is in ``pairs`` (:class:`PairFit`); ``kept_start`` lists the frames whose pair
    kept its start.
    """
    first, chain, pairs = _register(clouds, odometry, params, progress, cancel)
    check(cancel)
    merged = PointCloud.concatenate([c.transformed(t) for c, t in zip(clouds, chain, strict=True)])
    report(progress, 1.0, "stitched")
    return StitchResult(cloud=merged, poses=(first @ chain).tolist(), pairs=pairs)
