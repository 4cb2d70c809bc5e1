"""The Foxglove messages an MCAP export is made of (:mod:`pipeline.recorded.mcap_export`):
clouds packed for foxglove.PointCloud, poses as foxglove.FrameTransform, stalks, grasp points
and labels as foxglove.SceneUpdate primitives, joint states as foxglove.JointStates.

Foxglove's cylinders stand along their +z with ``size`` (x and y diameters, z height) about
their pose, which is the cylinder's centre; proto3 leaves fields at zero unwritten, so a
cylinder's ``bottom_scale`` / ``top_scale`` (0: a point) and colours' alpha are set explicitly.
The SDK is imported when a message is first made, not with this module.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.cloud import PointCloud
from pipeline.recorded.mcap_inputs import LabelMark
from pipeline.recorded.params import RGBA, McapParams
from pipeline.results import DetectionResult

if TYPE_CHECKING:
    from pipeline.twin.dataset import JointStates


def timestamp(ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def quaternion(R: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: stable for every angle)."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quaternion_z_to(direction: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) turning +z onto ``direction`` (Foxglove's cylinders stand along +z)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    w = 1.0 + d[2]
    if w < 1e-9:  # pointing down: half a turn about x
        return (1.0, 0.0, 0.0, 0.0)
    q = np.array([-d[1], d[0], 0.0, w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def pack_cloud(cloud: PointCloud) -> tuple[int, list[tuple[str, int, str]], bytes]:
    """``(point_stride, [(field, offset, numeric type)], data)`` of a foxglove.PointCloud:
    float32 x y z, and uint8 red green blue alpha when the cloud has colour (Foxglove's
    "RGBA (separate fields)" colour mode reads them)."""
    names = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.rgb is not None:
        names += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    dtype = np.dtype(names)
    packed = np.empty(len(cloud), dtype=dtype)
    for axis, name in enumerate("xyz"):
        packed[name] = cloud.xyz[:, axis]
    if cloud.rgb is not None:
        for channel, name in enumerate(("red", "green", "blue")):
            packed[name] = cloud.rgb[:, channel]
        packed["alpha"] = 255
    kinds = {"<f4": "Float32", "u1": "Uint8"}
    fields = [(n, int(dtype.fields[n][1]), kinds[t]) for n, t in names]  # type: ignore[index]
    return dtype.itemsize, fields, packed.tobytes()


def frame_transform(parent: str, child: str, pose: NDArray[np.float64], ns: int) -> Any:
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    x, y, z, w = quaternion(pose[:3, :3])
    t = pose[:3, 3]
    return FrameTransform(
        timestamp=timestamp(ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        rotation=Quaternion(x=x, y=y, z=z, w=w),
    )


def point_cloud(cloud: PointCloud, frame_id: str, ns: int) -> Any:
    from foxglove.messages import (
        PackedElementField,
        PackedElementFieldNumericType,
        Pose,
        Quaternion,
        Vector3,
    )
    from foxglove.messages import PointCloud as FoxgloveCloud

    stride, fields, data = pack_cloud(cloud)
    return FoxgloveCloud(
        timestamp=timestamp(ns),
        frame_id=frame_id,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        point_stride=stride,
        fields=[
            PackedElementField(name=n, offset=o, type=getattr(PackedElementFieldNumericType, t))
            for n, o, t in fields
        ],
        data=data,
    )


class Scene:
    """Foxglove scene primitives for stalks, points and text."""

    def __init__(self, params: McapParams) -> None:
        from foxglove import messages

        self.m = messages
        self.p = params

    def colour(self, rgba: RGBA) -> Any:
        return self.m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])

    def point(self, v: Sequence[float]) -> Any:
        return self.m.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def pose(self, at: Sequence[float], q: tuple[float, float, float, float]) -> Any:
        m = self.m
        return m.Pose(
            position=m.Vector3(x=float(at[0]), y=float(at[1]), z=float(at[2])),
            orientation=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def stalk(
        self, base: Sequence[float], top: Sequence[float], radius: float, rgba: RGBA
    ) -> dict[str, list[Any]]:
        """A cylinder from ``base`` to ``top`` with its axis as a line (the line shows where
        the cylinder is too thin to see from afar)."""
        m = self.m
        b, t = np.asarray(base, dtype=np.float64), np.asarray(top, dtype=np.float64)
        length = float(np.linalg.norm(t - b))
        q = quaternion_z_to(t - b) if length > 0 else (0.0, 0.0, 0.0, 1.0)
        cylinder = m.CylinderPrimitive(
            pose=self.pose((b + t) / 2.0, q),
            size=m.Vector3(x=2.0 * radius, y=2.0 * radius, z=length),
            bottom_scale=1.0,
            top_scale=1.0,
            color=self.colour(rgba),
        )
        line = m.LinePrimitive(
            type=m.LinePrimitiveLineType.LineList,
            pose=self.pose((0, 0, 0), (0.0, 0.0, 0.0, 1.0)),
            thickness=self.p.line_px,
            scale_invariant=True,
            points=[self.point(b), self.point(t)],
            color=self.colour((*rgba[:3], 1.0)),
        )
        return {"cylinders": [cylinder], "lines": [line]}

    def text(self, at: Sequence[float], words: str, rgba: RGBA) -> Any:
        return self.m.TextPrimitive(
            pose=self.pose(at, (0.0, 0.0, 0.0, 1.0)),
            billboard=True,
            font_size=self.p.text_px,
            scale_invariant=True,
            color=self.colour((*rgba[:3], 1.0)),
            text=words,
        )

    def entity(self, frame_id: str, ident: str, ns: int, meta: dict[str, Any], **prims: Any) -> Any:
        m = self.m
        return m.SceneEntity(
            timestamp=timestamp(ns),
            frame_id=frame_id,
            id=ident,
            frame_locked=True,
            metadata=[m.KeyValuePair(key=k, value=str(v)) for k, v in meta.items()],
            **prims,
        )

    def update(self, entities: list[Any]) -> Any:
        return self.m.SceneUpdate(entities=entities)


def result_scenes(scene: Scene, result: DetectionResult, frame_id: str, ns: int) -> tuple[Any, Any]:
    p = scene.p
    stalks = []
    for k, s in enumerate(result.stalks):
        rgba = p.target_rgba if result.target == k else p.stalk_rgba
        radius = s.radius if s.radius is not None else p.radius_unknown_m
        mm = "?" if s.radius is None else f"{2000 * s.radius:.1f}"
        prims = scene.stalk(s.base, s.top, radius, rgba)
        prims["texts"] = [scene.text(s.top, f"stalk {k}  d {mm} mm", rgba)]
        meta = {"k": k, "radius_m": s.radius, "score": s.score, "target": result.target == k}
        stalks.append(scene.entity(frame_id, f"stalk-{k}", ns, meta, **prims))
    grasps = []
    for j, g in enumerate(result.grasp_points):
        rgba = p.unreachable_rgba if g.reachable is False else p.grasp_rgba
        d = p.grasp_diameter_m
        sphere = scene.m.SpherePrimitive(
            pose=scene.pose(g.position, (0.0, 0.0, 0.0, 1.0)),
            size=scene.m.Vector3(x=d, y=d, z=d),
            color=scene.colour(rgba),
        )
        meta = {"index": j, "stalk": g.stalk, "reachable": g.reachable}
        grasps.append(scene.entity(frame_id, f"grasp-{j}", ns, meta, spheres=[sphere]))
    return scene.update(stalks), scene.update(grasps)


def label_scene(
    scene: Scene, labels: Sequence[LabelMark], frame_of: Callable[[int | None], str], ns: int
) -> Any:
    entities = []
    for n, lab in enumerate(labels):
        prims = scene.stalk(lab.base, lab.top, lab.radius_m, scene.p.label_rgba)
        ident = f"label-{lab.label_id if lab.label_id is not None else f'n{n}'}"
        meta = {"label_id": lab.label_id, "status": lab.status, "radius_m": lab.radius_m}
        entities.append(scene.entity(frame_of(lab.frame), ident, ns, meta, **prims))
    return scene.update(entities)


def joint_states_messages(js: JointStates) -> Iterator[tuple[int, Any]]:
    from foxglove.messages import JointState
    from foxglove.messages import JointStates as FoxgloveJoints

    def value(x: float) -> float | None:
        return None if math.isnan(x) else float(x)

    for i, ns in enumerate(js.stamp_ns.tolist()):
        joints = [
            JointState(
                name=name,
                position=value(js.position[i, j]),
                velocity=value(js.velocity[i, j]),
                effort=value(js.effort[i, j]),
            )
            for j, name in enumerate(js.names)
        ]
        yield int(ns), FoxgloveJoints(timestamp=timestamp(int(ns)), joints=joints)
