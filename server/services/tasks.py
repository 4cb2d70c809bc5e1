"""What jobs run in the worker processes: detection on a cloud or a dataset, twin generation.

Each function takes plain arguments (paths, JSON-able or validated parameters), calls the
library with the job's ``progress`` and ``cancel``, writes any file it makes atomically under
the data directory, and returns plain data for the server's process to store. Nothing here
touches the database.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel

from pipeline.progress import CancelToken, ProgressCallback

if TYPE_CHECKING:
    from pipeline.registry import Frames


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cloud_facts(path: Path, cloud: Any = None) -> dict[str, Any]:
    """What the store keeps of a cloud file: points, colour and normals, bounds, checksum;
    ``cloud`` is the file's cloud when the caller has read it already."""
    from pipeline.cloud import read_cloud

    cloud = read_cloud(path) if cloud is None else cloud
    # Column by column: NumPy reduces an (N, 3) array along axis 0 several times slower.
    cols = [cloud.xyz[:, k] for k in range(3)] if len(cloud) else None
    lo = None if cols is None else [float(c.min()) for c in cols]
    hi = None if cols is None else [float(c.max()) for c in cols]
    return {
        "points": len(cloud),
        "has_rgb": cloud.rgb is not None,
        "has_normals": cloud.normals is not None,
        "bounds_min": lo,
        "bounds_max": hi,
        "sha256": sha256_file(path),
        "size_bytes": path.stat().st_size,
        "format": path.suffix.lstrip(".").lower(),
    }


def detect_on_cloud(
    pipeline: str,
    params: BaseModel,
    cloud_path: str,
    up: list[float] | None,
    *,
    progress: ProgressCallback,
    cancel: CancelToken,
) -> dict[str, Any]:
    """A pipeline with its validated ``params`` on one stored cloud; the result JSON (SPEC
    section 3)."""
    import time

    from pipeline.cloud import read_cloud
    from pipeline.registry import PIPELINES

    t0 = time.perf_counter()
    cloud = read_cloud(cloud_path)
    load_s = time.perf_counter() - t0
    vertical = None if up is None else (up[0], up[1], up[2])
    result = PIPELINES[pipeline].run(cloud, params, up=vertical, progress=progress, cancel=cancel)
    result.timings_s = {"load": load_s, **result.timings_s}
    return {"result": result.model_dump(mode="json")}


def dataset_frames(ds: Any) -> Frames:
    """A loaded dataset's frames as a run takes them: its clouds, each frame's odometry (its
    pose where it has none: the stitching start) and the world's +z in the first frame's
    sensor frame (the up of a run on the dataset, whose results are in that frame)."""
    from pipeline.registry import Frames

    clouds = [f.cloud() for f in ds.frames]
    odometry = np.stack([f.odometry if f.odometry is not None else f.pose for f in ds.frames])
    up = ds.frames[0].pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return Frames(clouds, odometry, (float(up[0]), float(up[1]), float(up[2])))


def detect_on_dataset(
    pipeline: str,
    params: BaseModel,
    dataset_dir: str,
    stitched_path: str,
    up: list[float] | None,
    *,
    progress: ProgressCallback,
    cancel: CancelToken,
    with_facts: bool = False,
) -> dict[str, Any]:
    """A pipeline with its validated ``params`` on a dataset's frames, each its way
    (:meth:`pipeline.registry.Pipeline.run_frames`; pipeline C with the arm's reach, the robot
    at the last frame). The cloud it ran on, when not one frame (the stitched frames), is
    written to ``stitched_path``; the result is in the first frame's camera frame.
    ``with_facts`` adds the dataset's :func:`dataset_facts` (from the clouds already read) as
    ``facts``, and the seconds they took as ``facts_s``."""
    import time

    from hardware.reach import arm_reachability
    from pipeline.cloud import write_cloud
    from pipeline.registry import PIPELINES
    from pipeline.twin.dataset import load_dataset

    t0 = time.perf_counter()
    ds = load_dataset(dataset_dir)
    frames = dataset_frames(ds)
    load_s = time.perf_counter() - t0
    vertical = None if up is None else (up[0], up[1], up[2])
    # The arm's reach (a closure over the IK) is given to every pipeline; C prunes with it.
    ran = PIPELINES[pipeline].run_frames(
        frames, params, up=vertical, reachable=arm_reachability(), progress=progress,
        cancel=cancel,
    )  # fmt: skip
    result = ran.result
    result.timings_s = {"load": load_s, **result.timings_s}
    first = ds.frames[0].pose
    out: dict[str, Any] = {"result": result.model_dump(mode="json"), "pose": first.tolist()}
    if ran.stitched is not None:
        path = write_cloud(ran.stitched, stitched_path)
        out["stitched"] = {"path": stitched_path, **cloud_facts(path)}
    else:
        out["frame_cloud"] = 0
    if with_facts:
        t0 = time.perf_counter()
        out["facts"] = dataset_facts(Path(dataset_dir), ds, frames.clouds)
        out["facts_s"] = time.perf_counter() - t0
    return out


def generate_twin(
    request: dict[str, Any], out_dir: str, *, progress: ProgressCallback, cancel: CancelToken
) -> dict[str, Any]:
    """A twin dataset generated into ``out_dir``, and what the store keeps of it."""
    from pipeline.twin.generate import generate_dataset
    from pipeline.twin.variants import variant_params

    ds = generate_dataset(
        Path(out_dir),
        request["profile"],
        request["seed"],
        frames=request["frames"],
        row_length_m=request.get("row_length_m"),
        scale=request["scale"],
        stereo=request["stereo"],
        params=variant_params(request.get("variant", "mixed")),
        progress=progress,
        cancel=cancel,
    )
    return dataset_facts(Path(out_dir), ds)


def dataset_facts(root: Path, ds: Any, clouds: list[Any] | None = None) -> dict[str, Any]:
    """A loaded dataset's manifest facts and each frame's cloud facts (paths relative to
    ``root``); ``clouds`` are its frames' clouds when the caller has read them already."""
    frames = []
    for k, f in enumerate(ds.frames):
        cloud_path = root / f.entry.cloud
        frames.append(
            {
                "index": f.entry.index,
                "cloud": f.entry.cloud,
                "pose": f.pose.tolist(),
                **cloud_facts(cloud_path, None if clouds is None else clouds[k]),
            }
        )
    manifest = root / "manifest.json"
    return {
        "profile": ds.manifest.profile,
        "seed": ds.manifest.seed,
        "frames": frames,
        "has_truth": ds.manifest.truth is not None,
        "manifest_sha256": sha256_file(manifest),
        "generator": ds.manifest.generator,
    }


def capture_sweep(
    field_dir: str,
    out_dir: str,
    frames: int,
    scale: float,
    stereo: bool,
    first_frame_x_m: float,
    *,
    progress: ProgressCallback,
    cancel: CancelToken,
) -> dict[str, Any]:
    """The mast camera's frames of a sweep through the twin field in ``field_dir`` (same seed,
    row and parameters, so the same field), the first at ``first_frame_x_m``, as a dataset in
    ``out_dir``; what the store keeps of it."""
    from pipeline.twin.dataset import load_dataset
    from pipeline.twin.generate import generate_dataset, recorded_params

    field = load_dataset(field_dir)
    gen = field.manifest.generator or {}
    ds = generate_dataset(
        Path(out_dir),
        field.manifest.profile,
        field.manifest.seed,
        frames=frames,
        row_length_m=gen["row_length_m"],
        scale=scale,
        stereo=stereo,
        params=recorded_params(gen),
        first_frame_x_m=first_frame_x_m,
        progress=progress,
        cancel=cancel,
    )
    return dataset_facts(Path(out_dir), ds)


MAX_JOB_WARNINGS = 50
"""An ingest job's result keeps this many of its warnings' texts (and the count of all)."""


def ingest_recording(
    bag: str,
    out_dir: str,
    name: str,
    topics: dict[str, Any],
    params: dict[str, Any],
    *,
    progress: ProgressCallback,
    cancel: CancelToken,
) -> dict[str, Any]:
    """An uploaded recording at ``bag`` (called ``name`` in messages) ingested into ``out_dir``;
    what the store keeps of the dataset, and the warnings. If it fails, the recording is
    removed: only a recording that became a dataset is kept."""
    import warnings

    from pipeline.recorded.ingest import IngestParams, ingest_bag
    from pipeline.recorded.topics import IngestTopics

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ds = ingest_bag(
                Path(bag),
                Path(out_dir),
                IngestTopics.model_validate(topics),
                IngestParams.model_validate(params),
                name=name,
                progress=progress,
                cancel=cancel,
            )
    except BaseException:
        Path(bag).unlink(missing_ok=True)
        raise
    texts = [str(w.message) for w in caught]
    return {**dataset_facts(Path(out_dir), ds), "warnings": texts[:MAX_JOB_WARNINGS],
            "warning_count": len(texts)}  # fmt: skip


def row_map_job(
    dataset_dirs: list[str],
    params: dict[str, Any],
    plot_path: str,
    *,
    progress: ProgressCallback,
    cancel: CancelToken,
) -> dict[str, Any]:
    """The stalk map of a row from the datasets in ``dataset_dirs`` (in order along it), its
    plot written to ``plot_path``; the map JSON and its summary."""
    from pipeline.stalks.params import RowMapParams
    from pipeline.stalks.rowmap import row_map
    from pipeline.stalks.rowmap_plot import plot_png
    from pipeline.twin.dataset import load_dataset

    datasets = [load_dataset(d) for d in dataset_dirs]
    m = row_map(datasets, RowMapParams.model_validate(params), progress=progress, cancel=cancel)
    plot_png(m, plot_path)
    return {"map": m.model_dump(mode="json"), "summary": m.summary()}
