"""The 3-D view: a viser server beside the API that shows a run's cloud with its stalks, grasp
points and labels, and picks points on the cloud where a browser clicks.

viser serves its own client on its own port (where the API listens, :func:`listen_host`; it
moves on to the next port when the one asked for is taken, so the real one is read back with
``get_port()``), and the console embeds that client. It starts on first use, so the API
starts no slower for it.

The console gives the client a host name of another *site* than its own (:func:`viewer_host`):
Chromium's site isolation keys processes on the scheme and the registrable host, not the port,
so a frame on the console's host would share the console's renderer process, and a frame of
a large cloud drawn in software WebGL would hold up the console's e-stop button with it.

A shown scene hangs under one frame at the cloud's centroid, with every node in coordinates
relative to it sent as float32: viser's default float16 is millimetres off a metre from the
origin. A cloud is drawn with at most ``max_points`` of its points (a seeded random subset;
the run used them all): viser's client has no level of detail for point clouds, draws on
demand (on a change, while the camera moves, and once a second besides), and a browser without
a GPU draws a frame of millions of points far too slowly to turn the view. Point clouds are
not clickable in viser, so a click's ray is intersected with all the cloud's points here (not
only the drawn ones: the budget thins what is seen, not where a pick lands); stalks
(cylinders) and grasp points (spheres) are clickable handles.
What is shown is on the shared scene (every browser sees the run last shown); what a click
picked is the clicking client's own, marked on its own scene. Labels' ends can be dragged
(transform controls); the moves wait in :attr:`Viewer.moved` until a labeller saves them
through the API.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger("stalkbot.viewer")

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

PICK_RADIUS_M = 0.004
"""A point within this of a click's ray (at 1 m; it grows with distance) is on it."""
STALK_RGB = (230, 160, 20)
LABEL_RGB = (40, 120, 255)
GRASP_RGB = (230, 30, 30)
PICK_RGB = (255, 0, 255)
ARM_RGB = (60, 60, 60)


LOOPBACK_OTHER_SITE = {"localhost": "127.0.0.1", "127.0.0.1": "localhost", "::1": "localhost"}
"""This machine by a name of another site: what the 3-D view is given when the console was."""


def site(host: str) -> str:
    """What Chromium's site isolation keys a host on (the scheme aside): an IP address whole, a
    name by its last two labels. That is the registrable domain under the public suffix list's
    default rule, right for a private suffix (robot.lan, robot.local); under a public suffix of
    two labels (co.uk) it takes two sites for one, so it errs on saying "the same site"."""
    host = host.strip("[]").rstrip(".").lower()
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return ".".join(host.split(".")[-2:])


def viewer_host(console_host: str, configured: str | None = None) -> tuple[str, bool]:
    """The host name the browser should open the 3-D view by, given the one it opened the
    console by, and whether that is another site (then Chromium gives the view a renderer
    process of its own). ``configured`` (the ``viewer_host`` setting) comes first, then this
    machine's other loopback name; with neither of another site, the console's own host."""
    for host in (configured, LOOPBACK_OTHER_SITE.get(console_host.strip("[]").lower())):
        if host and site(host) != site(console_host):
            return host, True
    return console_host, False


def listen_host(api_host: str) -> str:
    """Where viser listens, given the API's address: where the names :func:`viewer_host` gives
    reach it. On loopback that is 127.0.0.1, which browsers reach as ``localhost`` too (they
    try every loopback address localhost has); "localhost" itself would make asyncio bind one
    socket per address, each on its own port when the port is 0."""
    return "127.0.0.1" if api_host.lower() == "localhost" else api_host


def quaternion_z_to(direction: F64) -> tuple[float, float, float, float]:
    """The rotation (w, x, y, z) turning +z onto ``direction`` (viser's cylinders stand on z)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return (1.0, 0.0, 0.0, 0.0) if d[2] > 0 else (0.0, 1.0, 0.0, 0.0)
    angle = math.atan2(s, float(d[2]))
    axis = axis / s * math.sin(angle / 2.0)
    return (math.cos(angle / 2.0), float(axis[0]), float(axis[1]), float(axis[2]))


def _quaternion(r: F64) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (float(w), float(x), float(y), float(z))


def arm_polyline(q: F64, config: Any) -> F64:
    """The arm drawn as points in the robot frame (m): the stage's foot, the carriage at the
    stage height, the elbow, the tool (:mod:`hardware.kinematics`)."""
    from hardware.kinematics import elbow_position, forward

    q = np.asarray(q, dtype=np.float64)
    h = float(q[0]) + config.stage.tool_offset_m
    elbow = elbow_position(config.arm, q)
    tool = forward(config.arm, config.stage, q)
    return np.array([[0.0, 0.0, 0.0], [0.0, 0.0, h], [elbow[0], elbow[1], h], tool])


def pick_on_ray(
    points: F32, origin: F64, direction: F64, radius_m: float = PICK_RADIUS_M
) -> int | None:
    """The index of the point nearest the ray's origin among those within ``radius_m`` (scaled
    by the distance along the ray, at least 1 m's worth) of the ray; None if none is. In
    float32, as the points are: they are near the origin of their frame (a shown cloud's are
    relative to its centroid), so that is micrometres, and a whole cloud is searched."""
    d = np.asarray(direction, dtype=np.float64)
    d = (d / np.linalg.norm(d)).astype(np.float32)
    rel = np.asarray(points, dtype=np.float32) - np.asarray(origin, dtype=np.float32)
    t = rel @ d
    rel -= t[:, None] * d  # now each point's offset from the ray
    off = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    near = np.flatnonzero((t > 0) & (off <= radius_m * np.maximum(t, 1.0)))
    if near.size == 0:
        return None
    return int(near[np.argmin(t[near])])


@dataclass
class Shown:
    """What the scene shows: the cloud (``cloud_key`` names its file version) and the run on
    it (None: the cloud alone), all the cloud's points (relative to ``origin``; picks search
    them), how many of them are drawn, and the names of its nodes."""

    cloud_key: str
    run_id: int | None
    origin: F64
    points: F32
    drawn: int
    nodes: list[str] = field(default_factory=list)
    pose: F64 | None = None
    """T_world_cloud, when the cloud's frame is known (then the arm is drawn in it)."""


@dataclass
class Pick:
    """A point a client's click picked on the shown cloud (the cloud's frame, metres)."""

    client_id: int
    run_id: int | None
    point: tuple[float, float, float]


class Viewer:
    """The viser server and what it shows (module docstring)."""

    def __init__(self, host: str, port: int, max_points: int) -> None:
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host = host
        self.max_points = max_points
        self.shown: Shown | None = None
        self.picks: dict[int, Pick] = {}
        self.moved: dict[int, dict[str, tuple[float, float, float]]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.server.scene.on_click()(self._on_click)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def alive(self) -> bool:
        """Whether viser's server still runs: the thread of its event loop, which serves the
        client and the scene (viser keeps it private; without it, whether the port answers)."""
        thread = getattr(getattr(self.server, "_websock_server", None), "_server_thread", None)
        if isinstance(thread, threading.Thread):
            return thread.is_alive()
        try:
            with socket.create_connection((self.host, self.port), timeout=1.0):
                return True
        except OSError:
            return False

    def close(self) -> None:
        self._stop.set()
        self.server.stop()

    def follow_arm(
        self, source: Callable[[], tuple[F64, F64]], config: Any, rate_hz: float = 10.0
    ) -> None:
        """Redraw the arm from ``source() -> (T_world_robot, q)`` at ``rate_hz`` until
        closed."""

        def loop() -> None:
            while not self._stop.wait(1.0 / rate_hz):
                try:
                    self.draw_arm(*source(), config)
                except Exception:  # a frame missed is redrawn at the next tick
                    log.debug("drawing the arm failed", exc_info=True)

        threading.Thread(target=loop, name="stalkbot-viewer-arm", daemon=True).start()

    def show(
        self,
        cloud_key: str,
        run_id: int | None,
        xyz: F64 | None,
        rgb: NDArray[np.uint8] | None,
        result: dict[str, Any],
        labels: list[dict[str, Any]],
        *,
        pose: F64 | None = None,
        frusta: list[F64] | None = None,
        fov_rad: float = 0.8,
        aspect: float = 1.6,
    ) -> Shown:
        """Show a cloud (``xyz`` metres, ``rgb`` or coloured by height) with a run's stalks
        (axis lines and cylinders) and grasp points (spheres), and labels (lines in blue). The
        cloud shown already (same ``cloud_key``) is not sent again: only what is on it is."""
        scene = self.server.scene
        with self._lock:
            shown = self.shown
            if shown is None or shown.cloud_key != cloud_key:
                if xyz is None:
                    raise ValueError(f"cloud {cloud_key} is not shown yet: its points are needed")
                if shown is not None:
                    scene.remove_by_name("/run")
                shown = self._show_cloud(cloud_key, xyz, rgb)
            else:
                for name in shown.nodes[1:]:
                    scene.remove_by_name(name)
            shown.run_id = run_id
            shown.pose = None if pose is None else np.asarray(pose, dtype=np.float64)
            shown.nodes = ["/run/cloud", *self._overlays(shown.origin, result, labels)]
            for i, t in enumerate(frusta or []):
                name = f"/run/frustum/{i}"
                t = np.asarray(t, dtype=np.float64)
                scene.add_camera_frustum(
                    name,
                    fov=fov_rad,
                    aspect=aspect,
                    scale=0.05,
                    color=(90, 90, 90),
                    wxyz=_quaternion(t[:3, :3]),
                    position=tuple(t[:3, 3] - shown.origin),
                )
                shown.nodes.append(name)
            self.shown = shown
            self.picks.clear()
            self.moved.clear()
            return shown

    def _show_cloud(self, cloud_key: str, xyz: F64, rgb: NDArray[np.uint8] | None) -> Shown:
        origin = np.asarray(xyz, dtype=np.float64).mean(axis=0)
        local = (np.asarray(xyz) - origin).astype(np.float32)
        keep = slice(None)
        if len(local) > self.max_points:
            keep = np.sort(np.random.default_rng(0).choice(len(local), self.max_points, False))
        drawn = local[keep]
        if rgb is not None:
            colours = np.asarray(rgb)[keep]
        else:  # coloured by height
            z = drawn[:, 2]
            f = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
            colours = (np.column_stack([f, 1.0 - np.abs(f - 0.5), 1.0 - f]) * 255).astype(np.uint8)
        scene = self.server.scene
        scene.add_frame("/run", show_axes=False, position=tuple(origin))
        scene.add_point_cloud("/run/cloud", drawn, colours, point_size=0.002, precision="float32")
        return Shown(cloud_key, None, origin, local, len(drawn))

    def _overlays(
        self, origin: F64, result: dict[str, Any], labels: list[dict[str, Any]]
    ) -> list[str]:
        scene = self.server.scene
        nodes = []
        for k, s in enumerate(result.get("stalks") or []):
            base = np.asarray(s["base"]) - origin
            top = np.asarray(s["top"]) - origin
            name = f"/run/stalk/{k}"
            scene.add_line_segments(
                name, np.array([[base, top]], dtype=np.float32), STALK_RGB, thickness=0.003
            )
            handle = scene.add_cylinder(
                f"{name}/cylinder",
                radius=float(s.get("radius") or 0.01),
                height=float(np.linalg.norm(top - base)),
                color=STALK_RGB,
                opacity=0.35,
                wxyz=quaternion_z_to(top - base),
                position=tuple((base + top) / 2.0),
            )
            handle.on_click(
                lambda _e: None
            )  # a clickable handle, as viser offers no pick on clouds
            nodes.append(name)
        for k, g in enumerate(result.get("grasp_points") or []):
            name = f"/run/grasp/{k}"
            handle = scene.add_icosphere(
                name,
                radius=0.008,
                color=GRASP_RGB,
                position=tuple(np.asarray(g["position"]) - origin),
            )
            handle.on_click(lambda _e: None)
            nodes.append(name)
        for label in labels:
            name = f"/run/label/{label['id']}"
            ends = np.array([[label["base"], label["top"]]], dtype=np.float64) - origin
            line = scene.add_line_segments(
                name, ends.astype(np.float32), LABEL_RGB, thickness=0.004
            )
            for i, end in enumerate(("base", "top")):
                # a label's ends drag in the view; a labeller saves them through the API (the
                # view's own client has no login, so it changes nothing stored by itself)
                grip = scene.add_transform_controls(
                    f"{name}/{end}",  # under the line: removed with it
                    scale=0.05,
                    disable_rotations=True,
                    position=tuple(ends[0, i]),
                )
                grip.on_update(self._mover(int(label["id"]), end, line, origin))
            nodes.append(name)
        return nodes

    def _mover(self, label_id: int, end: str, line: Any, origin: F64) -> Any:
        def moved(event: Any) -> None:
            local = np.asarray(event.target.position, dtype=np.float64)
            points = np.array(line.points, dtype=np.float32)
            points[0, 0 if end == "base" else 1] = local
            line.points = points
            world = local + origin
            self.moved.setdefault(label_id, {})[end] = (
                float(world[0]),
                float(world[1]),
                float(world[2]),
            )

        return moved

    def draw_arm(self, T_world_robot: F64, q: F64, config: Any) -> bool:
        """The arm in its pose, in the shown cloud's frame (when that frame is known): line
        segments from the stage's foot to the tool. False when nothing could be drawn."""
        shown = self.shown
        if shown is None or shown.pose is None:
            return False
        T_cloud_robot = np.linalg.inv(shown.pose) @ np.asarray(T_world_robot, dtype=np.float64)
        pts = arm_polyline(q, config) @ T_cloud_robot[:3, :3].T + T_cloud_robot[:3, 3]
        segments = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
        self.server.scene.add_line_segments("/arm", segments, ARM_RGB, thickness=0.01)
        return True

    def focus(self, point: tuple[float, float, float], distance_m: float = 0.6) -> None:
        """Turn every browser's camera to look at ``point`` (the cloud's frame) from
        ``distance_m`` away, along the way it looked before."""
        target = np.asarray(point, dtype=np.float64)
        for client in self.server.get_clients().values():
            cam = client.camera
            away = np.asarray(cam.position) - np.asarray(cam.look_at)
            n = float(np.linalg.norm(away))
            away = away / n if n > 1e-9 else np.array([0.0, -1.0, 0.0])
            cam.look_at = target
            cam.position = target + distance_m * away

    def pick(self, client_id: int, ray_origin: Any, ray_direction: Any) -> Pick | None:
        """What a client's click along a ray (the scene's frame) picks on the shown cloud
        (:func:`pick_on_ray` over all its points), kept as that client's pick; None when
        nothing is shown or the ray meets no point."""
        with self._lock:
            shown = self.shown
        if shown is None:
            return None
        origin = np.asarray(ray_origin, dtype=np.float64) - shown.origin
        i = pick_on_ray(shown.points, origin, np.asarray(ray_direction))
        if i is None:
            return None
        point = shown.points[i].astype(np.float64) + shown.origin
        pick = Pick(client_id, shown.run_id, (float(point[0]), float(point[1]), float(point[2])))
        self.picks[client_id] = pick
        return pick

    def _on_click(self, event: Any) -> None:
        pick = self.pick(event.client_id, event.ray_origin, event.ray_direction)
        if pick is not None:
            event.client.scene.add_icosphere(
                "/pick", radius=0.005, color=PICK_RGB, position=pick.point
            )
