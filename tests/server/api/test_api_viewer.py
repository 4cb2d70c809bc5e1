"""``/api/viewer``: the 3-D view's address has the viewer's own port and a host of another site
than the one the client reached the API by (the console's other loopback name, or the
``viewer_host`` setting), so Chromium runs it in a process of its own; where there is none it
is the client's host, and the answer says the view shares the console's process. A cloud over
the drawing budget is shown thinned, and the answer says how much."""

from __future__ import annotations

import urllib.request
from pathlib import Path

from api_support import open_api, stalk_cloud, upload


def test_the_viewer_url_is_on_the_other_loopback_name(tmp_path: Path) -> None:
    with open_api(tmp_path, viewer_port=0) as api:
        port = None
        for console, view in (("localhost", "127.0.0.1"), ("127.0.0.1", "localhost")):
            answer = api.client.get(f"http://{console}/api/viewer", headers=api.auth("viewer"))
            assert answer.status_code == 200
            port = api.app.state.viewer.port
            assert answer.json() == {
                "url": f"http://{view}:{port}",
                "isolated": True,
                "note": None,
            }
        # the viewer listens where both names reach it and serves viser's client
        for host in ("127.0.0.1", "localhost"):
            with urllib.request.urlopen(f"http://{host}:{port}/", timeout=10) as page:
                assert page.status == 200
                assert b"<html" in page.read().lower()


def test_a_plain_host_keeps_the_clients_host_name_and_says_it_is_not_isolated(
    tmp_path: Path,
) -> None:
    with open_api(tmp_path, viewer_port=0) as api:
        answer = api.client.get("/api/viewer", headers=api.auth("viewer")).json()
        port = api.app.state.viewer.port
        assert answer["url"] == f"http://testserver:{port}" and answer["isolated"] is False
        assert "shares the console's renderer process" in answer["note"]
        assert "STALKBOT_VIEWER_HOST" in answer["note"]


def test_the_viewer_host_setting_gives_the_views_host(tmp_path: Path) -> None:
    with open_api(tmp_path, viewer_port=0, viewer_host="10.0.0.7") as api:
        by_name = api.client.get("http://robot.lan/api/viewer", headers=api.auth("viewer"))
        port = api.app.state.viewer.port
        assert by_name.json() == {"url": f"http://10.0.0.7:{port}", "isolated": True, "note": None}
        # opened by that address itself there is no other site to give: said, not hidden
        by_ip = api.client.get("http://10.0.0.7/api/viewer", headers=api.auth("viewer")).json()
        assert by_ip["url"] == f"http://10.0.0.7:{port}" and by_ip["isolated"] is False


def test_a_cloud_over_the_budget_is_drawn_thinned(tmp_path: Path) -> None:
    with open_api(tmp_path, viewer_port=0, viewer_max_points=1000) as api:
        cloud = upload(api, stalk_cloud(tmp_path / "stalk.ply")).json()
        shown = api.client.post(
            "/api/viewer/show", json={"cloud_id": cloud["id"]}, headers=api.auth("viewer")
        )
        assert shown.status_code == 200, shown.text
        assert shown.json()["points"] == 15_000 and shown.json()["points_shown"] == 1000
