"""The 3-D view on a real viser server: a shown run has its cloud (recentred, float32) and one
node per detection and label; a cloud over the drawing budget is drawn thinned and picked in
full; a click's ray through a stalk picks a point on that stalk's surface, marked on the
clicking client's scene; the view's host is of another site than the console's."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from server.services.viewer import Viewer, pick_on_ray, quaternion_z_to


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def viewer() -> Iterator[Viewer]:
    v = Viewer("127.0.0.1", _free_port(), max_points=50_000)
    yield v
    v.close()


def _stalk_field(offset_m: float) -> tuple[np.ndarray, dict[str, Any]]:
    """Two upright 12 mm stalks 0.2 m apart, far from the origin; their surface points."""
    rng = np.random.default_rng(0)
    pts = []
    stalks = []
    for cx in (0.0, 0.2):
        phi = rng.uniform(0, 2 * np.pi, 20_000)
        z = rng.uniform(0.0, 0.5, 20_000)
        c = np.array([offset_m + cx, 1.0, 0.0])
        pts.append(np.column_stack([0.012 * np.cos(phi), 0.012 * np.sin(phi), z]) + c)
        top = c + np.array([0.0, 0.0, 0.5])
        stalks.append({"base": c.tolist(), "top": top.tolist(), "radius": 0.012})
    grasp = [{"position": [offset_m, 1.0 - 0.012, 0.25]}]
    return np.vstack(pts), {"stalks": stalks, "grasp_points": grasp}


def test_quaternion_turns_z_onto_the_axis() -> None:
    for d in ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 2.0, 3.0], [0.3, -0.1, 0.0]):
        w, x, y, z = quaternion_z_to(np.asarray(d))
        v = np.array([x, y, z])
        zed = np.array([0.0, 0.0, 1.0])
        turned = zed + 2 * w * np.cross(v, zed) + 2 * np.cross(v, np.cross(v, zed))
        assert np.allclose(turned, np.asarray(d) / np.linalg.norm(d), atol=1e-9), d


def test_pick_on_ray_takes_the_nearest_point_on_the_ray() -> None:
    pts = np.array([[0, 0, 1.0], [0, 0, 2.0], [0.5, 0, 1.5]], dtype=np.float32)
    assert pick_on_ray(pts, np.zeros(3), np.array([0, 0, 1.0])) == 0
    assert pick_on_ray(pts, np.array([0, 0, 1.5]), np.array([0, 0, 1.0])) == 1
    assert pick_on_ray(pts, np.zeros(3), np.array([1.0, 0, 0])) is None


def test_a_shown_run_and_a_click_on_a_stalk(viewer: Viewer) -> None:
    xyz, result = _stalk_field(offset_m=100.0)
    labels = [{"id": 7, "base": result["stalks"][1]["base"], "top": result["stalks"][1]["top"]}]
    shown = viewer.show("cloud-a", 3, xyz, None, result, labels)
    assert shown.nodes == [
        "/run/cloud",
        "/run/stalk/0",
        "/run/stalk/1",
        "/run/grasp/0",
        "/run/label/7",
    ]
    assert shown.points.dtype == np.float32 and len(shown.points) == shown.drawn == 40_000
    # recentred float32: a metre-scale offset keeps sub-micrometre positions
    assert np.abs(shown.points.astype(np.float64) + shown.origin - xyz).max() < 1e-5
    assert viewer.url.startswith("http://127.0.0.1:")

    @dataclass
    class Click:  # what viser hands a click callback: the clicking client and its ray
        client: Any
        client_id: int
        ray_origin: tuple[float, float, float]
        ray_direction: tuple[float, float, float]

    # from the camera's side (y < 1), straight at the first stalk's axis at 0.3 m up
    viewer._on_click(Click(viewer.server, 5, (100.0, 0.0, 0.3), (0.0, 1.0, 0.0)))
    pick = viewer.picks[5]
    assert pick.run_id == 3
    p = np.asarray(pick.point)
    assert abs(np.hypot(p[0] - 100.0, p[1] - 1.0) - 0.012) < 0.002  # on the near surface
    assert p[1] < 1.0 and abs(p[2] - 0.3) < 0.01

    # the same cloud again with one label less: the points stay, the overlays are redrawn
    again = viewer.show("cloud-a", None, xyz, None, {}, [])
    assert again.nodes == ["/run/cloud"] and again.points is shown.points


def test_a_large_cloud_is_drawn_thinned_and_picked_in_full(viewer: Viewer) -> None:
    xyz = np.random.default_rng(1).uniform(-1, 1, (120_000, 3))
    shown = viewer.show("cloud-b", 1, xyz, None, {"stalks": [], "grasp_points": []}, [])
    assert shown.drawn == 50_000 and len(shown.points) == 120_000
    assert shown.nodes == ["/run/cloud"]
    drawn = np.asarray(viewer.server.scene._handle_from_node_name["/run/cloud"].points)
    assert len(drawn) == 50_000  # what viser sends its clients
    seen = {tuple(p) for p in drawn}
    hidden = [i for i, p in enumerate(shown.points) if tuple(p) not in seen]
    assert len(hidden) == 70_000
    # a ray up from a millimetre under a point that is not drawn picks that very point
    for i in hidden[:: len(hidden) // 20]:
        pick = viewer.pick(1, xyz[i] - (0.0, 0.0, 0.001), (0.0, 0.0, 1.0))
        assert pick is not None and pick.point == pytest.approx(xyz[i], abs=1e-5)


def test_frusta_and_the_arm_in_the_clouds_frame(viewer: Viewer) -> None:
    from hardware.config import RobotConfig

    xyz, result = _stalk_field(offset_m=0.0)
    pose = np.eye(4)
    pose[:3, 3] = (2.0, 0.0, 1.0)  # the cloud's frame, 2 m along the row and 1 m up
    frame = np.eye(4)
    frame[0, 3] = 0.1
    shown = viewer.show("c", 1, xyz, None, result, [], pose=pose, frusta=[np.eye(4), frame])
    assert shown.nodes[-2:] == ["/run/frustum/0", "/run/frustum/1"]
    robot = np.eye(4)
    robot[:3, 3] = (2.0, 0.0, 0.0)  # standing under the cloud's origin
    cfg = RobotConfig()
    assert viewer.draw_arm(robot, np.array([0.6, 0.0, 0.0]), cfg)
    # the arm straight out along robot x: its tool 1 m below the cloud's origin height
    from server.services.viewer import arm_polyline

    pts = arm_polyline(np.array([0.6, 0.0, 0.0]), cfg)
    assert pts[-1][0] == pytest.approx(cfg.arm.link1_length_m + cfg.arm.link2_length_m)
    viewer.show("d", None, xyz, None, {}, [])  # a cloud of no known frame: no arm
    assert not viewer.draw_arm(robot, np.zeros(3), cfg)


def test_the_views_host_is_another_site_than_the_consoles() -> None:
    from server.services.viewer import listen_host, site, viewer_host

    assert site("robot.lan") == site("viewer.robot.lan") == "robot.lan"
    assert site("[::1]") == "::1" and site("127.0.0.1") != site("localhost")
    assert viewer_host("localhost") == ("127.0.0.1", True)
    assert viewer_host("LOCALHOST") == ("127.0.0.1", True)
    assert viewer_host("127.0.0.1") == ("localhost", True)
    assert viewer_host("::1") == ("localhost", True)
    assert viewer_host("robot.lan") == ("robot.lan", False)
    assert viewer_host("robot.lan", "192.168.1.5") == ("192.168.1.5", True)
    # a setting of the console's own site is no use: the loopback name, else the console's
    assert viewer_host("view.robot.lan", "robot.lan") == ("view.robot.lan", False)
    assert viewer_host("127.0.0.1", "127.0.0.1") == ("localhost", True)
    assert listen_host("localhost") == "127.0.0.1"
    assert listen_host("0.0.0.0") == "0.0.0.0" and listen_host("127.0.0.1") == "127.0.0.1"
