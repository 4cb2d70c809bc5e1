"""Generate a twin dataset: field, poses, rendered stereo pairs, clouds, stereo clouds, truth.

Everything random comes from the seed through independent streams (variation, field, motion,
odometry, cloud noise, sensor noise), so the same seed gives byte-identical files, and nothing
time-dependent goes into them. The dataset is written into a temporary sibling of ``out`` and
renamed into place at the end; on any failure or interruption the temporary directory is
removed, so ``out`` is either complete or absent.
"""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from pipeline.cloud import PointCloud, atomic_directory, atomic_write
from pipeline.errors import StalkbotError
from pipeline.evaluate import Truth, TruthStalk
from pipeline.frontend.params import BmParams, SgbmParams
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.twin import labels as lab
from pipeline.twin.cameras import PROFILES, CameraProfile, q_matrix, shrink_intrinsics
from pipeline.twin.dataset import (
    FORMAT_VERSION,
    MANIFEST,
    CalibrationModel,
    FrameModel,
    Manifest,
    TwinDataset,
    load_dataset,
)
from pipeline.twin.field import generate_field, mesh_field
from pipeline.twin.frames import DEPTH_SCALE_M, sensed_view, write_frame, write_stereo
from pipeline.twin.noise import noisy_cloud
from pipeline.twin.params import (
    HARD_CASES,
    FieldParams,
    TwinParams,
)
from pipeline.twin.poses import odometry, trajectory
from pipeline.twin.render import Scene, View, corner_attributes, sensor_noise, shrink
from pipeline.twin.request import TwinRequest
from pipeline.twin.specs import FieldGeometry

F64 = NDArray[np.float64]
MIN_VISIBLE_POINTS = 50


def apply_variation(params: TwinParams, rng: np.random.Generator) -> TwinParams:
    """``params`` with the variation ranges drawn (a no-op if variation is disabled)."""
    v = params.variation
    if not v.enabled:
        return params
    f = params.field
    density = rng.uniform(*v.density)
    field = f.model_copy(
        update={
            "plant_spacing_min_m": f.plant_spacing_min_m / density,
            "plant_spacing_max_m": f.plant_spacing_max_m / density,
            "lean_max_rad": rng.uniform(*v.lean_max_rad),
            "leaf_probability": rng.uniform(*v.leaf_probability),
            "tiller_probability": rng.uniform(*v.tiller_probability),
            "vine_probability": rng.uniform(*v.vine_probability),
        }
    )
    render = params.render.model_copy(
        update={
            "flash_gain": rng.uniform(*v.flash_gain),
            "ambient": rng.uniform(*v.ambient),
            "sky": rng.uniform(*v.sky),
        }
    )
    return params.model_copy(
        update={
            "field": field,
            "render": render,
            "variation": v.model_copy(update={"enabled": False}),
        }
    )


def _ceil16(x: float) -> int:
    return max(16, int(np.ceil(x / 16.0)) * 16)


def stereo_matcher_params(profile: CameraProfile, focal_px: float) -> SgbmParams | BmParams:
    """Search range from the profile's depth range at the matched images' focal length."""
    fb = focal_px * profile.baseline_m
    lo = int(np.floor(fb / profile.max_range_m))
    num = _ceil16(fb / profile.min_range_m - lo + 1)
    if profile.matcher == "bm":
        return BmParams(min_disparity=lo, num_disparities=num, block_size=11)
    # Colour matching with the LR check: the twin's stereo clouds as they were made before
    # the matcher's defaults became grey and unchecked.
    return SgbmParams(
        min_disparity=lo,
        num_disparities=num,
        block_size=5,
        mode="sgbm",
        lr_check=True,
        match_colour=True,
    )


def _check_args(out: Path, profile: str, seed: int, frames: int, scale: float) -> None:
    try:
        TwinRequest(profile=profile, seed=seed, frames=frames, scale=scale)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise StalkbotError(str(err.get("ctx", {}).get("error", err["msg"]))) from exc
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StalkbotError(
            f"{out}: already exists and is not an empty directory; choose a new output directory"
        )
    parent = out.resolve().parent
    if not parent.is_dir():
        raise StalkbotError(f"{out}: parent directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise StalkbotError(f"{out}: parent directory {parent} is not writable")


def generate_dataset(
    out: Path,
    profile: str,
    seed: int,
    frames: int = TwinRequest.model_fields["frames"].default,
    row_length_m: float | None = None,
    scale: float = TwinRequest.model_fields["scale"].default,
    *,
    stereo: bool = TwinRequest.model_fields["stereo"].default,
    params: TwinParams | None = None,
    first_frame_x_m: float | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> TwinDataset:
    """Generate a twin dataset in ``out`` (which must not exist or be empty) and load it.

    ``profile`` is a key of :data:`pipeline.twin.cameras.PROFILES`; ``frames`` stereo frames
    are taken every 0.1 m along the row; ``row_length_m`` (default: just what the frames see)
    makes a longer row for traversals; ``scale`` in (0, 1] multiplies the camera's full
    resolution; ``stereo`` adds OpenCV stereo clouds; ``params`` overrides any setting (with
    its ``variation`` the field and lighting are re-drawn per seed); ``first_frame_x_m``
    (default: where the frames see the most) places the first frame along a ``row_length_m``
    row, within :func:`first_frame_range_m`. The same seed, profile, row length and field
    parameters grow the same field wherever its frames are taken. The format is that of
    :mod:`pipeline.twin.dataset`. Bad arguments raise :class:`StalkbotError` before anything
    is written; :class:`Cancelled` (or any failure) leaves no ``out`` behind.
    """
    out = Path(out)
    _check_args(out, profile, seed, frames, scale)
    with atomic_directory(out, "dataset") as tmp:
        _generate_into(
            tmp,
            PROFILES[profile],
            seed,
            frames,
            row_length_m,
            scale,
            stereo,
            params or TwinParams(),
            first_frame_x_m,
            progress,
            cancel,
        )
    report(progress, 1.0, "done")
    return load_dataset(out)


def _translate(x: float) -> F64:
    t = np.eye(4)
    t[0, 3] = x
    return t


def _far_m(prof: CameraProfile, fp: FieldParams) -> float:
    """The farthest the frames see into the field (the far row, if there is one)."""
    return min(prof.max_range_m, prof.distance_m + (fp.row_spacing_m if fp.far_row else 0.0) + 0.3)


def first_frame_range_m(
    prof: CameraProfile, frames: int, row_length_m: float
) -> tuple[float, float]:
    """Where the first of ``frames`` frames can be taken along a ``row_length_m`` row (x, m):
    every frame keeps the imaged row in view."""
    span = (frames - 1) * prof.step_m
    half_near = prof.view_half_width(prof.distance_m) + 0.05
    return half_near, row_length_m - span - half_near


def _layout(
    prof: CameraProfile,
    frames: int,
    row_length_m: float | None,
    far_m: float,
    first_frame_x_m: float | None = None,
) -> tuple[float, float]:
    """(row length, x of the first frame)."""
    span = (frames - 1) * prof.step_m
    half_far = prof.view_half_width(far_m) + 0.1
    if row_length_m is None:
        if first_frame_x_m is not None:
            raise StalkbotError("a first frame position needs a row length to place it in")
        return span + 2.0 * half_far, half_far
    lo, hi = first_frame_range_m(prof, frames, row_length_m)
    if hi < lo:
        raise StalkbotError(
            f"row length {row_length_m} m is too short for {frames} frames every "
            f"{prof.step_m} m; it needs at least {span + 2.0 * lo:.2f} m"
        )
    if first_frame_x_m is None:
        return row_length_m, min(half_far, 0.5 * (row_length_m - span))
    if not lo <= first_frame_x_m <= hi:
        raise StalkbotError(
            f"first frame at x {first_frame_x_m:.3f} m: {frames} frames of a {row_length_m} m "
            f"row start between {lo:.3f} and {hi:.3f} m"
        )
    return row_length_m, first_frame_x_m


def grow_field(
    prof: CameraProfile, params: TwinParams, seed: int, row_length_m: float
) -> FieldGeometry:
    """The field of a generation with ``seed`` and (already varied) ``params`` over
    ``row_length_m``: the same stalks and leaves whatever frames are taken of it."""
    r_field = np.random.default_rng(np.random.SeedSequence(seed).spawn(6)[1])
    z_cap = prof.view_heights(_far_m(prof, params.field))[1] + 0.15
    return generate_field(
        params.field, r_field, (0.0, row_length_m), prof.distance_m, z_cap, prof.field_view()
    )


def regrow_field(ds: TwinDataset) -> FieldGeometry:
    """The field a twin dataset was generated in, grown again from its manifest (seed, row
    length, the parameters it recorded)."""
    gen = ds.manifest.generator or {}
    if "params" not in gen or "row_length_m" not in gen:
        raise StalkbotError(f"{ds.root}: not a twin dataset (its manifest names no generator)")
    params = recorded_params(gen)
    return grow_field(PROFILES[ds.manifest.profile], params, ds.manifest.seed, gen["row_length_m"])


def recorded_params(generator: dict[str, Any]) -> TwinParams:
    """The parameters a twin dataset's manifest (its ``generator``) records. One generated
    before the hard cases (issue 16) records none of their probabilities: they were off in its
    field, so they are 0 here, not the default mix."""
    raw = dict(generator["params"])
    raw["field"] = {**dict.fromkeys(HARD_CASES, 0.0), **raw.get("field", {})}
    return TwinParams.model_validate(raw)


def _generate_into(
    root: Path,
    prof: CameraProfile,
    seed: int,
    n_frames: int,
    row_length_m: float | None,
    scale: float,
    stereo: bool,
    base_params: TwinParams,
    first_frame_x_m: float | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> None:
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]
    r_var, _, r_motion, r_odo, r_noise, r_sensor = streams  # the field's: grow_field
    params = apply_variation(base_params, r_var)
    fp = params.field
    far_m = _far_m(prof, fp)
    length, x_start = _layout(prof, n_frames, row_length_m, far_m, first_frame_x_m)
    z_cap = prof.view_heights(far_m)[1] + 0.15
    report(progress, 0.0, "growing the field")
    field = grow_field(prof, params, seed, length)
    mesh = mesh_field(field, fp, z_cap)
    check(cancel)
    poses, planar = trajectory(prof, n_frames, x_start, field.ground, params.motion, r_motion)
    odo = odometry(prof, planar, float(poses[0][2, 3]), params.odometry, r_odo)

    K, w, h = prof.intrinsics(scale)
    k = prof.cloud_factor(scale)
    Kc = shrink_intrinsics(K, k)
    B = prof.baseline_m
    matcher = (params.bm if prof.matcher == "bm" else params.sgbm) or stereo_matcher_params(
        prof, float(Kc[0, 0])
    )
    tri_x = mesh.vertices[mesh.triangles, 0]
    tri_lo, tri_hi = tri_x.min(axis=1), tri_x.max(axis=1)
    corners = corner_attributes(mesh)  # once: each frame's scene takes its triangles' share
    half = prof.view_half_width(prof.max_range_m) + 0.1
    (root / "frames").mkdir()
    entries: list[FrameModel] = []
    counts: list[dict[int, int]] = []
    view = partial(sensed_view, K, w, h, prof, params.render)
    stereo_writer = partial(write_stereo, root, k, matcher, q_matrix(Kc, B), prof.max_range_m)
    # Three workers: one renders the right view beside the main thread's left view, two
    # write and stereo-match the previous frame meanwhile; numpy and OpenCV release the GIL.
    # Open3D's cast_rays holds it, so each cast uses Open3D's own threads (nthreads=0) to
    # keep the cores busy meanwhile. Randomness stays on the main thread, in frame order
    # (sensor noise is drawn before the views are rendered), so files do not depend on
    # timing.
    with ThreadPoolExecutor(max_workers=3) as pool:
        pending: list[Future[None]] = []
        for i, (pose, odo_pose) in enumerate(zip(poses, odo, strict=True)):
            check(cancel)
            report(progress, 0.05 + 0.9 * i / n_frames, f"frame {i + 1} of {n_frames}")
            cx = pose[0, 3]
            keep = (tri_hi >= cx - half) & (tri_lo <= cx + half)
            # take, not corners[:, keep], whose result is not C-contiguous (each hit's gather
            # would then copy the whole array first).
            scene = Scene(mesh.select(keep), corners=corners.take(np.flatnonzero(keep), axis=1))
            light = (pose @ np.array([B / 2.0, 0.0, 0.0, 1.0]))[:3]
            left_noise = sensor_noise(h, w, params.render, r_sensor, prof.grayscale)
            right_noise = sensor_noise(h, w, params.render, r_sensor, prof.grayscale)
            job = pool.submit(view, scene, pose @ _translate(B), light, right_noise)
            left, left_img = view(scene, pose, light, left_noise)
            right_img = job.result()[1]
            cloud, cloud_labels = _truth_cloud(left, left_img, K, k, B, prof, params, r_noise)
            counts.append(_count(cloud_labels))
            stem = f"frames/{i:04d}"
            e = FrameModel(
                index=i,
                left=f"{stem}_left.png",
                right=f"{stem}_right.png",
                cloud=f"{stem}_cloud.ply",
                pose=pose.tolist(),
                odometry=odo_pose.tolist(),
                labels=f"{stem}_labels.npy",
                depth=f"{stem}_depth.png",
                label_image=f"{stem}_label.png",
                stereo_cloud=f"{stem}_stereo.ply" if stereo else None,
            )
            entries.append(e)
            for done in pending:
                done.result()  # at most one frame waits to be written
            check(cancel)
            pending = [
                pool.submit(write_frame, root, e, left_img, right_img, left, cloud, cloud_labels)
            ]
            if stereo:
                pending.append(pool.submit(stereo_writer, e, left_img, right_img))
        for done in pending:
            done.result()

    truth = _truth(field, counts, prof, x_start)
    truth.write(root / "truth.json")
    manifest = Manifest(
        format_version=FORMAT_VERSION,
        profile=prof.name,
        seed=seed,
        calibration=CalibrationModel(
            K=K.tolist(),
            Q=q_matrix(K, B).tolist(),
            baseline_m=B,
            width=w,
            height=h,
            grayscale=prof.grayscale,
        ),
        cloud_downsample=k,
        depth_scale_m=DEPTH_SCALE_M,
        frames=entries,
        truth="truth.json",
        generator={
            "name": "stalkbot twin",
            "scale": scale,
            "row_length_m": length,
            "camera": prof.model_dump(),
            "params": params.model_dump(mode="json"),
            "matcher": matcher.model_dump(mode="json") if stereo else None,
        },
    )
    with atomic_write(root / MANIFEST, "w") as f:
        f.write(manifest.model_dump_json(indent=1))  # type: ignore[arg-type]


def _truth(
    field: FieldGeometry, counts: list[dict[int, int]], prof: CameraProfile, x_start: float
) -> Truth:
    """Every stalk of the field with its visible points per frame; the window is the span of
    heights the camera sees at the imaged row."""
    heights = prof.view_heights(prof.distance_m)
    ground_z = float(field.ground.height(x_start, prof.distance_m))
    window = (max(0.0, heights[0]) + ground_z, heights[1] + ground_z)
    mid = 0.5 * (window[0] + window[1])
    stalks = []
    for s in field.stalks:
        per_frame = [c.get(s.id, 0) for c in counts]
        along = (mid - s.base[2]) / max(s.axis[2], 0.1)
        stalks.append(
            TruthStalk(
                id=s.id,
                base=tuple(s.base.tolist()),
                top=tuple(s.top.tolist()),
                radius=float(s.radius_at(along)),
                visible_points=int(sum(per_frame)),
                plant=s.plant,
                row=s.row,
                height_m=s.height_m,
                rind_strength_n=s.rind_strength_n,
                visible_points_per_frame=per_frame,
            )
        )
    return Truth(
        frame="world", window_m=window, min_visible_points=MIN_VISIBLE_POINTS, stalks=stalks
    )


def _truth_cloud(
    left: View,
    left_img: NDArray[np.uint8],
    K: F64,
    k: int,
    B: float,
    prof: CameraProfile,
    params: TwinParams,
    rng: np.random.Generator,
) -> tuple[PointCloud, NDArray[np.int32]]:
    """The noisy truth cloud: one left-view pixel per k x k block (exact hits; colour from the
    shrunk left image, the block's average), at the matched images' focal length."""
    left_small = shrink(left_img, k)
    hc, wc = left_small.shape[:2]
    o = k // 2
    K_sub = K.copy()
    K_sub[:2] /= k
    K_sub[0, 2], K_sub[1, 2] = (K[0, 2] - o) / k, (K[1, 2] - o) / k
    return noisy_cloud(
        left.depth[o::k, o::k][:hc, :wc],
        left.labels[o::k, o::k][:hc, :wc],
        left_small,
        K_sub,
        B,
        (0.05, prof.max_range_m),
        params.noise,
        rng,
    )


def _count(cloud_labels: NDArray[np.int32]) -> dict[int, int]:
    sid = cloud_labels[cloud_labels >= lab.STALK_BASE] - lab.STALK_BASE
    if not len(sid):
        return {}
    c = np.bincount(sid)
    return {int(i): int(n) for i, n in enumerate(c) if n}
