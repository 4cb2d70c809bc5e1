"""A dataset and what was found in it, as an MCAP file that opens in Foxglove.

Written with the Foxglove SDK (``foxglove-sdk``), so every message has one of Foxglove's
published schemas (protobuf) and the app draws it without set-up. Topics, each present only when
it has a message:

=========================  ========================  ===============================================
topic                      schema                    what
=========================  ========================  ===============================================
``/tf``                    foxglove.FrameTransforms  ``world`` to each frame's sensor, at its time
``/stalkbot/cloud``        foxglove.PointCloud       each frame's cloud in its sensor's frame
                                                     (float32 x y z, uint8 red green blue alpha)
``/stalkbot/detections``   foxglove.SceneUpdate      the result's stalks: cylinder, axis, text
``/stalkbot/grasp_points`` foxglove.SceneUpdate      the result's grasp points: spheres
``/stalkbot/labels``       foxglove.SceneUpdate      labelled stalks: cylinder and axis
``/stalkbot/joint_states`` foxglove.JointStates      the recording's joint states, and the
                                                     arm's during each automated reading
``/stalkbot/force``        stalkbot.ForceSample      one JSON message per force-trace sample
``/stalkbot/readings``     stalkbot.Reading          one JSON message per penetrometer reading
=========================  ========================  ===============================================

Frames: ``world`` (the dataset's, +z up) and one per dataset frame, ``camera_<index>`` (or
``<sensor_frame>_<index>`` for a recording that names its sensor), placed by the frame's pose
``T_world_sensor``. The result is in the frame of the cloud it was found in (a run on a
dataset: the first frame's, :func:`server.services.tasks.detect_on_dataset`); a label names its
frame.

Times: a frame's ``stamp_ns`` when every frame has one (a recording), else ``start_ns`` plus
:attr:`McapParams.frame_spacing_s` per frame (the twin). The scene updates are logged at the
first frame's time, so they show from the start; a reading's force samples and the arm's joint
states during it at the reading's ``start_ns`` plus their time since the routine's first sample
(a reading without a start follows the frames, one after another).

The messages themselves are made in :mod:`pipeline.recorded.foxglove_messages`, from the
export's inputs (:mod:`pipeline.recorded.mcap_inputs`) and settings
(:mod:`pipeline.recorded.params`). The file is written beside the target and renamed onto it
at the end, so a failed or cancelled export leaves nothing behind (and a file already there as
it was). Each export logs through a :class:`foxglove.Context` of its own: nothing is logged to
(or left in) the SDK's global context.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.cloud import atomic_write
from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken, ProgressCallback, check, report
from pipeline.recorded import foxglove_messages as fm
from pipeline.recorded.mcap_inputs import CloudFrame, ForceTrace, LabelMark
from pipeline.recorded.params import McapParams
from pipeline.results import DetectionResult

if TYPE_CHECKING:  # the dataset module loads OpenCV: imported when a dataset is exported
    from pipeline.twin.dataset import TwinDataset

WORLD_FRAME = "world"
TOPIC_TF = "/tf"
TOPIC_CLOUD = "/stalkbot/cloud"
TOPIC_DETECTIONS = "/stalkbot/detections"
TOPIC_GRASP = "/stalkbot/grasp_points"
TOPIC_LABELS = "/stalkbot/labels"
TOPIC_JOINTS = "/stalkbot/joint_states"
TOPIC_FORCE = "/stalkbot/force"
TOPIC_READINGS = "/stalkbot/readings"

FORCE_SCHEMA: dict[str, Any] = {
    "title": "stalkbot.ForceSample",
    "type": "object",
    "description": "one sample of a penetrometer force trace",
    "properties": {
        "reading_id": {"type": ["integer", "null"]},
        "label_id": {"type": ["integer", "null"]},
        "t_s": {"type": "number", "description": "time since the trace began, s"},
        "force_n": {"type": "number", "description": "needle force, N"},
    },
}
READING_SCHEMA: dict[str, Any] = {
    "title": "stalkbot.Reading",
    "type": "object",
    "description": "a rind penetrometer reading",
    "properties": {
        "reading_id": {"type": ["integer", "null"]},
        "label_id": {"type": ["integer", "null"]},
        "peak_force_n": {"type": ["number", "null"]},
        "diameter_m": {"type": ["number", "null"]},
        "outcome": {"type": ["string", "null"]},
        "samples": {"type": "integer"},
    },
}


@dataclass
class McapSummary:
    """What an export wrote: the file, its size, the messages per topic and the seconds taken."""

    path: Path
    size_bytes: int
    messages: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def dataset_frames(dataset: TwinDataset) -> list[CloudFrame]:
    """The dataset's frames as :class:`CloudFrame` (clouds read when exported)."""
    return [CloudFrame(f.cloud, f.pose, f.entry.stamp_ns, f.index) for f in dataset.frames]


def frame_name(index: int, sensor: str | None = None) -> str:
    """The frame id of dataset frame ``index``: ``camera_<index>`` or ``<sensor>_<index>``."""
    return f"{sensor or 'camera'}_{index}"


class _Writer:
    """The channels of one export on a private context, and the messages logged per topic."""

    def __init__(self, context: Any) -> None:
        from foxglove import channels

        self.context = context
        self.counts: dict[str, int] = {}
        self._made: dict[str, Any] = {}
        self._kinds: dict[str, Callable[[str], Any]] = {
            TOPIC_TF: lambda t: channels.FrameTransformsChannel(t, context=context),
            TOPIC_CLOUD: lambda t: channels.PointCloudChannel(t, context=context),
            TOPIC_DETECTIONS: lambda t: channels.SceneUpdateChannel(t, context=context),
            TOPIC_GRASP: lambda t: channels.SceneUpdateChannel(t, context=context),
            TOPIC_LABELS: lambda t: channels.SceneUpdateChannel(t, context=context),
            TOPIC_JOINTS: lambda t: channels.JointStatesChannel(t, context=context),
            TOPIC_FORCE: lambda t: self._json(t, FORCE_SCHEMA),
            TOPIC_READINGS: lambda t: self._json(t, READING_SCHEMA),
        }

    def _json(self, topic: str, schema: dict[str, Any]) -> Any:
        from foxglove import Channel

        return Channel(topic, schema=schema, context=self.context)

    def log(self, topic: str, message: Any, log_time_ns: int) -> None:
        """Log ``message`` on ``topic`` (its channel made on first use) at ``log_time_ns``."""
        channel = self._made.get(topic)
        if channel is None:
            channel = self._made[topic] = self._kinds[topic](topic)
        channel.log(message, log_time=int(log_time_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        import foxglove.channel

        for channel in self._made.values():
            channel.close()
            # foxglove.Channel keeps every JSON channel in a module-level table for
            # foxglove.log(); an export's channels must not outlive it there.
            getattr(foxglove.channel, "_channels_by_id", {}).pop(channel.id(), None)
        self._made.clear()


def _frame_times(frames: Sequence[CloudFrame], start_ns: int, spacing_s: float) -> list[int]:
    if all(f.stamp_ns is not None for f in frames):
        return [int(f.stamp_ns) for f in frames]  # type: ignore[arg-type]
    step = round(spacing_s * 1e9)
    return [start_ns + i * step for i in range(len(frames))]


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _trace_messages(
    traces: Sequence[ForceTrace], after_ns: int, gap_s: float
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    cursor = after_ns
    for tr in traces:
        force = np.asarray(tr.force_n, dtype=np.float64).reshape(-1)
        t_s = np.asarray(tr.t_s, dtype=np.float64).reshape(-1)
        if force.shape != t_s.shape:
            raise StalkbotError(
                f"reading {tr.reading_id}: the force trace has {force.size} forces and "
                f"{t_s.size} times; they must pair up"
            )
        if not (np.isfinite(force).all() and np.isfinite(t_s).all()):
            raise StalkbotError(f"reading {tr.reading_id}: the force trace has NaN or infinity")
        start = tr.start_ns if tr.start_ns is not None else cursor
        joint_t = np.zeros(0) if tr.joints is None else tr.joints.stamp_ns / 1e9
        times = np.concatenate([t_s, joint_t])
        t0 = float(times.min()) if times.size else 0.0
        if tr.start_ns is None:  # placed: the next one starts a gap after this one ends
            span = float(times.max()) - t0 if times.size else 0.0
            cursor += round((span + gap_s) * 1e9)
        if tr.joints is not None:
            shifted = replace(
                tr.joints, stamp_ns=(start + np.round((joint_t - t0) * 1e9)).astype(np.int64)
            )
            for ns, message in fm.joint_states_messages(shifted):
                yield TOPIC_JOINTS, ns, message
        ids = {"reading_id": tr.reading_id, "label_id": tr.label_id}
        yield (
            TOPIC_READINGS,
            int(start),
            {
                **ids,
                "peak_force_n": _finite_or_none(tr.peak_force_n),
                "diameter_m": _finite_or_none(tr.diameter_m),
                "outcome": tr.outcome,
                "samples": int(force.size),
            },
        )
        for f, t in zip(force.tolist(), t_s.tolist(), strict=True):
            sample = {**ids, "t_s": t, "force_n": f}
            yield TOPIC_FORCE, int(start + round((t - t0) * 1e9)), sample


class _KeepWriteError:
    """The file the SDK writes to, keeping the first write error: the SDK only logs a failed
    write and later reports "attempted another write after a write method failed"."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.error: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        try:
            return int(self.f.write(data))
        except OSError as exc:
            self.error = self.error or exc
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        return int(self.f.seek(offset, whence))

    def flush(self) -> None:
        self.f.flush()


def _compression(name: str) -> Any:
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    kinds = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
    return MCAPWriteOptions(compression=kinds[name])


def write_mcap(
    out: str | Path,
    source: TwinDataset | Sequence[CloudFrame],
    result: DetectionResult | None = None,
    *,
    labels: Sequence[LabelMark] = (),
    traces: Sequence[ForceTrace] = (),
    result_frame: int | None = None,
    start_ns: int = 0,
    metadata: dict[str, str] | None = None,
    params: McapParams | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> McapSummary:
    """Write ``source`` (a dataset, or frames), ``result`` (in the frame of dataset frame
    ``result_frame``, default the first), ``labels`` and penetrometer ``traces`` to the MCAP
    file ``out``; the module docstring lists the topics. Frames without stamps are placed from
    ``start_ns`` on. A bad input or an unwritable ``out`` raises :class:`StalkbotError`;
    nothing is left at ``out`` unless the whole file was written."""
    import foxglove
    from foxglove.messages import FrameTransforms

    from pipeline.twin.dataset import TwinDataset

    t_start = time.perf_counter()
    p = params or McapParams()
    out = Path(out)
    dataset = source if isinstance(source, TwinDataset) else None
    frames = dataset_frames(source) if isinstance(source, TwinDataset) else list(source)
    if not frames:
        raise StalkbotError("nothing to export: no frames")
    sensor = dataset.manifest.sensor_frame if dataset is not None else None
    indices = [f.index for f in frames]
    first = result_frame if result_frame is not None else indices[0]
    wanted = [("the result's frame", first)] + [("a label's frame", lb.frame) for lb in labels]
    for what, idx in wanted:
        if idx is not None and idx not in indices:
            raise StalkbotError(f"{what} {idx} is not one of the frames {indices}")

    def frame_of(idx: int | None) -> str:
        return frame_name(first if idx is None else idx, sensor)

    if out.is_dir():
        raise StalkbotError(f"{out}: is a directory; give a file name such as run.mcap")
    times = _frame_times(frames, start_ns, p.frame_spacing_s)
    t0 = min(times)
    joints = dataset.joint_states() if dataset is not None else None
    scene = fm.Scene(p)
    # Everything but the clouds is small: gathered, then logged in time order between them.
    small: list[tuple[int, int, str, Any]] = []

    def add(topic: str, ns: int, message: Any) -> None:
        small.append((int(ns), len(small), topic, message))

    for f, ns in zip(frames, times, strict=True):
        tf = fm.frame_transform(WORLD_FRAME, frame_name(f.index, sensor), f.pose, ns)
        add(TOPIC_TF, ns, FrameTransforms(transforms=[tf]))
    if result is not None:
        stalks, grasps = fm.result_scenes(scene, result, frame_of(None), t0)
        add(TOPIC_DETECTIONS, t0, stalks)
        add(TOPIC_GRASP, t0, grasps)
    if labels:
        add(TOPIC_LABELS, t0, fm.label_scene(scene, labels, frame_of, t0))
    if joints is not None:
        for ns, message in fm.joint_states_messages(joints):
            add(TOPIC_JOINTS, ns, message)
    after = max(times) + round(p.frame_spacing_s * 1e9)
    for topic, ns, message in _trace_messages(traces, after, p.trace_gap_s):
        add(topic, ns, message)
    small.sort(key=lambda m: (m[0], m[1]))
    order = sorted(range(len(frames)), key=lambda i: times[i])

    context = foxglove.Context()
    writer = _Writer(context)
    sink: _KeepWriteError | None = None
    try:
        with atomic_write(out) as fh:
            sink = _KeepWriteError(fh)
            with foxglove.open_mcap(
                sink, context=context, writer_options=_compression(p.compression)
            ) as mcap:
                info = {"generator": "stalkbot", **(metadata or {})}
                if dataset is not None:
                    info |= {"dataset_profile": dataset.profile, "dataset_seed": str(dataset.seed)}
                if result is not None:
                    info |= {"pipeline": result.pipeline, "result_frame": frame_of(None)}
                mcap.write_metadata("stalkbot", {k: str(v) for k, v in info.items()})
                k = 0
                for n, i in enumerate(order):
                    check(cancel)
                    while k < len(small) and small[k][0] <= times[i]:
                        writer.log(small[k][2], small[k][3], small[k][0])
                        k += 1
                    name = frame_name(frames[i].index, sensor)
                    message = fm.point_cloud(frames[i].load(), name, times[i])
                    writer.log(TOPIC_CLOUD, message, times[i])
                    # A failed write only shows when the writer next flushes or closes: find
                    # out after each cloud, not after logging everything else into the void.
                    mcap.flush()
                    report(progress, (n + 1) / (len(order) + 1), f"frame {n + 1} of {len(order)}")
                for ns, _, topic, message in small[k:]:
                    writer.log(topic, message, ns)
                check(cancel)
            writer.close()
    except StalkbotError:
        raise
    except OSError as exc:
        raise StalkbotError(f"{out}: cannot write the MCAP file ({exc.strerror or exc})") from exc
    except RuntimeError as exc:  # the SDK's FoxgloveError
        cause = sink.error if sink is not None else None
        why = (cause.strerror or str(cause)) if cause is not None else str(exc).splitlines()[0]
        raise StalkbotError(f"{out}: cannot write the MCAP file ({why})") from exc
    finally:
        writer.close()
    report(progress, 1.0, "written")
    return McapSummary(out, out.stat().st_size, dict(writer.counts), time.perf_counter() - t_start)
