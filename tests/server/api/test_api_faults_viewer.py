"""The 3-D view dying underneath the API, for real: the viser server runs in the API's process
(server/services/viewer.py), so "killed" is the nearest an in-process server comes to it: its event
loop stopped from outside, as a crash in it would (the thread ends, its port answers no more),
or its server stopped. The API keeps serving, the e-stop latches, and the next
``GET /api/viewer`` and ``POST /api/viewer/show`` bring the view back with the cloud in it."""

from __future__ import annotations

import urllib.request
from pathlib import Path

import pytest
from api_support import open_api, stalk_cloud, upload
from fault_support import estop_holds, moves_again, reset_robot, wait_for

from server.services.viewer import Viewer

pytestmark = pytest.mark.slow


def _serves(port: int) -> bool:
    """Whether viser's client is served on ``port`` (its page's HTML within 2 s)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as page:
            return page.status == 200 and b"<html" in page.read().lower()
    except OSError:
        return False


def _kill(v: Viewer, how: str) -> None:
    if how == "crashed":
        # viser's loop stopped under it: the thread ends mid-serve, nothing is closed
        loop = v.server._websock_server._background_event_loop
        assert loop is not None
        loop.call_soon_threadsafe(loop.stop)
    else:
        v.server.stop()


# the crash is the test's own doing: viser's thread ends on it, its coroutine left unfinished
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("how", ["crashed", "stopped"])
def test_fault_viewer_killed_under_the_api(tmp_path: Path, how: str) -> None:
    with open_api(tmp_path / "data", viewer_port=0) as api:
        cloud = upload(api, stalk_cloud(tmp_path / "stalk.ply")).json()
        shown = api.ok("POST", "/api/viewer/show", "viewer", json={"cloud_id": cloud["id"]})
        assert shown["points_shown"] > 0
        first: Viewer = api.app.state.viewer
        assert first.alive and _serves(first.port)

        _kill(first, how)
        wait_for(lambda: not first.alive, 5, "the view stopped")
        assert not _serves(first.port)
        assert api.client.get("/api/health").status_code == 200
        reset_robot(api)
        estop_holds(api)

        url = api.ok("GET", "/api/viewer", "viewer")["url"]
        again: Viewer = api.app.state.viewer
        assert again is not first and again.alive
        assert url.endswith(f":{again.port}") and _serves(again.port)
        shown = api.ok("POST", "/api/viewer/show", "viewer", json={"cloud_id": cloud["id"]})
        assert shown["points_shown"] > 0 and again.shown is not None
        assert api.ok("GET", "/api/viewer", "viewer")["url"] == url  # started once, kept
        moves_again(api)
