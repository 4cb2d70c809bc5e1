"""``/api/viewer``: the 3-D view's address is the one the client reached the API by, with the
viewer's own port, so a console opened through a container's published port finds it."""

from __future__ import annotations

import urllib.request
from pathlib import Path

from api_support import open_api


def test_the_viewer_url_uses_the_clients_host_name_and_the_viewers_port(tmp_path: Path) -> None:
    with open_api(tmp_path, viewer_port=0) as api:
        answer = api.client.get("/api/viewer", headers=api.auth("viewer"))
        assert answer.status_code == 200
        port = api.app.state.viewer.port
        assert answer.json()["url"] == f"http://testserver:{port}"
        # the viewer listens on the API's address (127.0.0.1 here) and serves viser's client
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            assert page.status == 200
            assert b"<html" in page.read().lower()
