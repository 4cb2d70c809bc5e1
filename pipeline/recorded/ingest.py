"""A recording (ROS 1 bag, ROS 2 bag, MCAP) ingested into the dataset format the twin writes
(:mod:`pipeline.twin.dataset`), so every pipeline, the server and the console take it.

Frames come from a PointCloud2 topic (each message a frame: its cloud as it was recorded, in
the sensor's frame, and its other fields, ``intensity``, ``ring``..., as
``frames/NNNN_fields.npz``), or from a stereo pair (each left image with the right image nearest
in stamp: both rectified from their CameraInfo and written as PNGs, the cloud matched by
:mod:`pipeline.frontend.stereo`, the calibration in the manifest). Topics are named or picked
(:mod:`pipeline.recorded.topics`).

Each frame's ``pose`` is T_odom_base of the odometry message nearest in stamp (within
``sync_tolerance_s``) composed with the sensor's mount (:mod:`pipeline.recorded.sync`: REP 103's
optical rotation for optical frames and stereo clouds, else the identity), and ``odometry`` is
the same matrix, since it is odometry. A frame with no odometry message near enough is dropped
with a warning; if no frame has one (odometry on another clock), every pose is the mount alone
and ``odometry`` is null, with one warning saying so. Without odometry likewise. Joint states,
all of them, go to ``joint_states.npz``.

Bad input is refused with a one-line error naming the bag and the message, or skipped with a
:class:`~pipeline.recorded.sync.RecordingWarning` naming it (a stamp that goes backwards, a
cloud with no finite point, a left image with no right one); NaN points are dropped with a
:class:`~pipeline.cloud.NonFinitePointsWarning`. The dataset is written into a staged folder
(:func:`~pipeline.cloud.atomic_directory`): it appears whole or not at all.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cloud import PointCloud, atomic_directory, atomic_write, write_cloud
from pipeline.errors import Cancelled, InputFileError, StalkbotError
from pipeline.frontend.params import SgbmParams
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.recorded.bag import Bag, RawMessage, open_bag
from pipeline.recorded.sync import (
    JointLog,
    Monotonic,
    RecordingWarning,
    Track,
    base_from_sensor,
    frame_id,
    is_optical,
    odometry_pose,
    stamp_ns,
)
from pipeline.recorded.topics import IngestTopics, resolve_topics
from pipeline.twin.dataset import (
    MANIFEST,
    Manifest,
    TwinDataset,
    load_dataset,
    write_image,
    write_joint_states,
)

PROFILE = "recorded"


class IngestParams(BaseModel):
    """How a recording is ingested (ours: the thesis recorded no bags).

    ``sync_tolerance_s``: a stereo pair's images, and a frame and its odometry, are matched by
    the nearest header stamp within this (50 ms: half a frame at 10 Hz, and the period of 20 Hz
    odometry). ``keep_fields``: write a cloud's fields other than x/y/z/colour per frame.
    ``max_frames``: stop after that many frames (None: all). ``rectify``: ``auto`` rectifies
    images unless their topic is an ``image_rect`` one or their CameraInfo has no distortion and
    no rotation; ``yes``/``no`` force it. ``stereo``: the matcher for clouds made from stereo
    pairs. ``max_range_m``: drop points farther than this from the sensor (None keeps all): a
    lidar sees 200 m of road, pipeline B wants the rows beside the robot (its histograms refuse
    a cloud much wider than 40 m at 1 cm bins).
    """

    model_config = ConfigDict(extra="forbid")

    sync_tolerance_s: float = Field(0.05, gt=0.0, le=10.0)
    keep_fields: bool = True
    max_frames: int | None = Field(None, ge=1)
    rectify: Literal["auto", "yes", "no"] = "auto"
    stereo: SgbmParams = Field(default_factory=SgbmParams)
    max_range_m: float | None = Field(None, gt=0.0)

    @property
    def tolerance_ns(self) -> int:
        return round(self.sync_tolerance_s * 1e9)


@dataclass
class _Frame:
    stamp: int
    files: dict[str, str]
    points: int
    optical: bool
    where: str


@dataclass
class _Output:
    """The frames written so far into the staged folder."""

    root: Path
    keep_fields: bool
    frames: list[_Frame] = field(default_factory=list)
    sensor_frame: str | None = None
    grayscale: bool = False

    def add(
        self,
        stamp: int,
        cloud: PointCloud,
        fields: dict[str, NDArray[Any]],
        optical: bool,
        where: str,
        images: tuple[NDArray[Any], NDArray[Any]] | None = None,
    ) -> None:
        i = len(self.frames)
        files = {"cloud": f"frames/{i:04d}_cloud.ply"}
        write_cloud(cloud, self.root / files["cloud"])
        if self.keep_fields and fields:
            files["fields"] = f"frames/{i:04d}_fields.npz"
            with atomic_write(self.root / files["fields"]) as f:
                np.savez(f, **fields)
        if images is not None:
            for side, img in zip(("left", "right"), images, strict=True):
                files[side] = f"frames/{i:04d}_{side}.png"
                write_image(self.root / files[side], img)
        self.frames.append(_Frame(stamp, files, len(cloud), optical, where))

    def drop_and_renumber(self, keep: list[bool]) -> None:
        """Remove the frames not kept and renumber the rest (files renamed down in order, so
        none overwrites a kept one)."""
        kept: list[_Frame] = []
        for frame, k in zip(self.frames, keep, strict=True):
            if not k:
                for rel in frame.files.values():
                    (self.root / rel).unlink()
                continue
            j = len(kept)
            for key, rel in list(frame.files.items()):
                new = f"frames/{j:04d}_{rel.split('_', 1)[1]}"
                if new != rel:
                    (self.root / rel).rename(self.root / new)
                    frame.files[key] = new
            kept.append(frame)
        self.frames = kept


def _warn(text: str) -> None:
    warnings.warn(text, RecordingWarning, stacklevel=3)


def _read_side_topics(
    bag: Bag, topics: IngestTopics, monotonic: Monotonic, cancel: CancelToken | None
) -> tuple[Track, JointLog, dict[str, Any]]:
    """Odometry, joint states and the first CameraInfo of each camera, in one pass."""
    wanted = [t for t in (topics.odometry, topics.joints) if t]
    infos = {t: None for t in (topics.left_info, topics.right_info) if t}
    track, joints = Track(), JointLog()
    for m in bag.messages([*wanted, *infos]):
        check(cancel)
        if m.topic in infos:
            if infos[m.topic] is None:
                infos[m.topic] = bag.decode(m)
            continue
        msg = bag.decode(m)
        t = stamp_ns(msg, m.log_ns)
        if not monotonic.accept(m.topic, m.index, t):
            continue
        if m.topic == topics.odometry:
            track.add(t, odometry_pose(msg))
        else:
            joints.add(t, msg, m.where)
    return track, joints, infos


def _cloud_frames(
    bag: Bag,
    topic: str,
    out: _Output,
    params: IngestParams,
    monotonic: Monotonic,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> None:
    from pipeline.recorded.pointcloud2 import decode_pointcloud2

    total = max(1, bag.count([topic]))
    for m in bag.messages([topic]):
        check(cancel)
        msg = bag.decode(m)
        t = stamp_ns(msg, m.log_ns)
        if not monotonic.accept(m.topic, m.index, t):
            continue
        decoded = decode_pointcloud2(msg, m.where)
        if len(decoded.cloud) == 0:
            _warn(f"{m.where}: no point with finite coordinates (of {decoded.dropped}); skipped")
            continue
        cloud, fields = decoded.cloud, decoded.fields
        if params.max_range_m is not None:
            near = np.einsum("ij,ij->i", cloud.xyz, cloud.xyz) <= params.max_range_m**2
            cloud, fields = cloud.select(near), {k: v[near] for k, v in fields.items()}
            if len(cloud) == 0:
                _warn(f"{m.where}: no point within {params.max_range_m} m; skipped")
                continue
        frame = frame_id(msg)
        if out.sensor_frame is None:
            out.sensor_frame = frame
        out.add(t, cloud, fields, is_optical(frame), m.where)
        report(progress, 0.05 + 0.9 * (m.index + 1) / total, f"frame {len(out.frames)}")
        if params.max_frames is not None and len(out.frames) >= params.max_frames:
            return


def _stereo_frames(
    bag: Bag,
    topics: IngestTopics,
    infos: dict[str, Any],
    out: _Output,
    params: IngestParams,
    monotonic: Monotonic,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> dict[str, Any]:
    """Frames from the stereo pair; returns the manifest's calibration."""
    from pipeline.frontend.stereo import compute_disparity, disparity_to_cloud
    from pipeline.recorded.images import (
        camera_model,
        check_size,
        decode_compressed,
        decode_image,
        stereo_rig,
        to_uint8_pair,
    )

    left_t, right_t = str(topics.left), str(topics.right)
    cams = {}
    for side, info in (("left", topics.left_info), ("right", topics.right_info)):
        cams[side] = camera_model(infos[info], f"topic {info} message 0")
    force = {"yes": True, "no": False}.get(params.rectify)
    if force is None and "image_rect" in left_t and "image_rect" in right_t:
        force = False
    rig = stereo_rig(
        cams["left"], cams["right"], rectify=force, where=f"topics {left_t}, {right_t}"
    )

    def pixels(m: RawMessage, msg: Any, side: str) -> NDArray[Any]:
        compressed = m.msgtype.endswith("CompressedImage")
        img = decode_compressed(msg, m.where) if compressed else decode_image(msg, m.where)
        info = topics.left_info if side == "left" else topics.right_info
        check_size(img, cams[side], m.where, str(info))
        return img

    pending: dict[str, list[tuple[int, RawMessage, Any]]] = {left_t: [], right_t: []}
    total = max(1, bag.count([left_t, right_t]))
    done = 0
    for m in bag.messages([left_t, right_t]):
        check(cancel)
        done += 1
        msg = bag.decode(m)
        t = stamp_ns(msg, m.log_ns)
        if not monotonic.accept(m.topic, m.index, t):
            continue
        pending[m.topic].append((t, m, msg))
        # Both streams run forward in stamp: pair their heads, or drop the older head when it
        # is too old for anything still to come on the other side.
        lefts, rights = pending[left_t], pending[right_t]
        while lefts and rights:
            (tl, ml, l_msg), (tr, mr, r_msg) = lefts[0], rights[0]
            if abs(tl - tr) <= params.tolerance_ns:
                lefts.pop(0)
                rights.pop(0)
                left, right = to_uint8_pair(pixels(ml, l_msg, "left"), pixels(mr, r_msg, "right"))
                left, right = rig.rectify(left, right)
                disparity = compute_disparity(left, right, params.stereo)
                cloud = disparity_to_cloud(disparity, left, rig.Q)
                if params.max_range_m is not None:
                    cloud = cloud.select(np.linalg.norm(cloud.xyz, axis=1) <= params.max_range_m)
                if len(cloud) == 0:
                    _warn(f"{ml.where}: stereo matching found no point; skipped")
                    continue
                if out.sensor_frame is None:
                    out.sensor_frame = frame_id(l_msg) or None
                    out.grayscale = left.ndim == 2
                out.add(tl, cloud, {}, True, ml.where, (left, right))
                report(progress, 0.05 + 0.9 * done / total, f"frame {len(out.frames)}")
                if params.max_frames is not None and len(out.frames) >= params.max_frames:
                    lefts.clear()
                    return _calibration(rig, out.grayscale)
            elif tl < tr:
                _warn(f"{ml.where}: no {right_t} image within {params.sync_tolerance_s} s; skipped")
                lefts.pop(0)
            else:
                rights.pop(0)
    for _, ml, _ in pending[left_t]:
        _warn(f"{ml.where}: no {right_t} image within {params.sync_tolerance_s} s; skipped")
    return _calibration(rig, out.grayscale)


def _calibration(rig: Any, grayscale: bool) -> dict[str, Any]:
    return {
        "K": rig.K.tolist(),
        "Q": rig.Q.tolist(),
        "baseline_m": rig.baseline_m,
        "width": rig.width,
        "height": rig.height,
        "grayscale": grayscale,
    }


def _poses(
    out: _Output, track: Track, topic: str | None, params: IngestParams
) -> list[tuple[NDArray[np.float64], bool]]:
    """Each frame's (pose, from odometry); drops the frames odometry cannot place."""
    matched = [track.at(f.stamp, params.tolerance_ns) if len(track) else None for f in out.frames]
    if topic is not None and len(track) and not any(p is not None for p in matched):
        frames = [f.stamp / 1e9 for f in out.frames]
        _warn(
            f"odometry topic {topic}: no message within {params.sync_tolerance_s} s of any frame "
            f"(odometry stamps {track.stamps[0] / 1e9:.3f}..{track.stamps[-1] / 1e9:.3f} s, "
            f"frames {min(frames):.3f}..{max(frames):.3f} s: another clock?); the poses are "
            "the sensor's mount alone, with no odometry"
        )
    elif len(track):
        for f, p in zip(out.frames, matched, strict=True):
            if p is None:
                _warn(f"{f.where}: no {topic} message within {params.sync_tolerance_s} s; skipped")
        out.drop_and_renumber([p is not None for p in matched])
        matched = [p for p in matched if p is not None]
    return [
        ((np.eye(4) if p is None else p) @ base_from_sensor(f.optical), p is not None)
        for f, p in zip(out.frames, matched, strict=True)
    ]


def ingest_bag(
    bag: Path | str,
    out: Path | str,
    topics: IngestTopics | None = None,
    params: IngestParams | None = None,
    *,
    name: str | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> TwinDataset:
    """Ingest the recording ``bag`` into a new dataset folder ``out`` (see the module doc);
    ``name`` is what messages and the manifest call the bag (default: its path / file name).
    Returns the dataset as loaded back."""
    params = params or IngestParams()
    out_path = Path(out)
    with open_bag(bag, name) as b:
        try:
            return _ingest(b, out_path, topics, params, name, progress, cancel)
        except StalkbotError as exc:
            if isinstance(exc, InputFileError | Cancelled) or not str(exc).startswith("topic"):
                raise
            raise b.error(str(exc)) from exc  # a message's problem: name its bag too


def _ingest(
    b: Bag,
    out_path: Path,
    topics: IngestTopics | None,
    params: IngestParams,
    name: str | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> TwinDataset:
    chosen = resolve_topics(b, topics or IngestTopics())
    with atomic_directory(out_path, "dataset") as root:
        report(progress, 0.0, "reading odometry and joint states")
        monotonic = Monotonic()
        track, joints, infos = _read_side_topics(b, chosen, monotonic, cancel)
        (root / "frames").mkdir()
        output = _Output(root, params.keep_fields)
        calibration = None
        if chosen.cloud is not None:
            _cloud_frames(b, chosen.cloud, output, params, monotonic, progress, cancel)
        else:
            calibration = _stereo_frames(
                b, chosen, infos, output, params, monotonic, progress, cancel
            )
        if not output.frames:
            raise b.error("no frame could be read (see the warnings)")
        poses = _poses(output, track, chosen.odometry, params)
        if not output.frames:
            raise b.error(f"no frame has a {chosen.odometry} message near it")
        js = joints.states()
        if js is not None:
            write_joint_states(root / "joint_states.npz", js)
        frames = [
            {
                "index": i,
                **f.files,
                "pose": pose.tolist(),
                "odometry": pose.tolist() if from_odometry else None,
                "stamp_ns": f.stamp,
                "points": f.points,
            }
            for i, (f, (pose, from_odometry)) in enumerate(zip(output.frames, poses, strict=True))
        ]
        source = {
            "bag": name or b.path.name,
            "format": b.format,
            "topics": chosen.model_dump(exclude_none=True),
        }
        manifest = {
            "format_version": 1,
            "profile": PROFILE,
            "seed": None,
            "calibration": calibration,
            "frames": frames,
            "truth": None,
            "sensor_frame": output.sensor_frame,
            "joint_states": None if js is None else "joint_states.npz",
            "generator": {"source": source, "params": params.model_dump(mode="json")},
        }
        with atomic_write(root / MANIFEST, "w") as f:
            f.write(Manifest.model_validate(manifest).model_dump_json(indent=1))  # type: ignore[arg-type]
        check(cancel)
    report(progress, 1.0, f"{len(frames)} frames")
    return load_dataset(out_path)
