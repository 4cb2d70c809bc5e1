"""An upload cut off mid-stream, for real: a raw socket sends ``POST /api/clouds`` (multipart)
with its full Content-Length declared, sends half the body and closes. Nothing of it is kept:
no file in ``clouds/`` (nor the upload's temporary there), no row, no temporary file left open
by the server's process; the server keeps serving, the e-stop latches, the next upload works."""

from __future__ import annotations

import os
import socket
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from api_support import Api, live_server, upload
from fault_support import estop_holds, reset_robot

from pipeline.cloud import PointCloud, write_cloud

pytestmark = pytest.mark.slow

BOUNDARY = "stalkbot-cut-upload"


def _multipart(name: str, payload: bytes) -> bytes:
    head = (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head + payload + f"\r\n--{BOUNDARY}--\r\n".encode()


def _open_temporaries() -> set[str]:
    """Files this process holds open in the system's temporary folder (a spooled upload's
    file has no name there, but its descriptor stays until it is closed)."""
    tmp = os.path.realpath(tempfile.gettempdir())
    held = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if target.startswith(tmp + "/") and target.endswith("(deleted)"):
            held.add(f"{fd}:{target}")
    return held


def _cut_upload(port: int, token: str, body: bytes, sent_fraction: float) -> set[str]:
    """Declare ``body``'s length, send ``sent_fraction`` of it, then close the connection;
    the temporaries this process held just before it closed."""
    head = (
        "POST /api/clouds HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Authorization: Bearer {token}\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head)
        cut = int(len(body) * sent_fraction)
        for i in range(0, cut, 65536):  # in pieces, as a network delivers it
            s.sendall(body[i : min(cut, i + 65536)])
        time.sleep(0.3)  # the server has read what came
        spooled = _open_temporaries()
    # the socket is closed here, the rest never sent
    return spooled


def _stored(api: Api) -> tuple[int, set[str]]:
    total = api.ok("GET", "/api/clouds", "viewer")["total"]
    folder = api.settings.data / "clouds"
    return total, {p.name for p in folder.iterdir()} if folder.is_dir() else set()


def test_fault_upload_cut_off_mid_stream(api: Api, tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    xyz = rng.uniform(-1.0, 1.0, (120_000, 3))  # about 3 MB: past the 1 MB kept in memory
    cloud = write_cloud(PointCloud(xyz), tmp_path / "cut.ply")
    body = _multipart("cut.ply", cloud.read_bytes())
    before = _stored(api)
    held = _open_temporaries()
    with live_server(api.app) as url:
        port = int(url.rsplit(":", 1)[1])
        for fraction in (0.5, 0.05, 0.999):
            spooled = _cut_upload(port, api.tokens["labeller"], body, fraction)
            if fraction * len(body) > 1.2e6:  # past the part kept in memory: on disk meanwhile
                assert spooled - held, "no temporary while the upload came in"
            time.sleep(0.5)  # the server notices the closed connection
            assert _stored(api) == before, fraction
            assert _open_temporaries() <= held, (fraction, _open_temporaries() - held)
            assert httpx.get(f"{url}/api/health", timeout=10).status_code == 200
        reset_robot(api)
        estop_holds(api)
        api.ok("POST", "/api/robot/reset")
    r = upload(api, cloud)
    assert r.status_code == 201 and r.json()["points"] == 120_000, r.text
    total, names = _stored(api)
    assert total == before[0] + 1 and len(names - before[1]) == 1
    assert not [n for n in names if n.startswith(".upload-")]
