"""Health, cloud uploads read back (facts and file bytes), and bad uploads refused with a reason:
not a cloud, a wrong suffix, a truncated PLY, NaN coordinates, and a declared 2 GB body refused
from its Content-Length before any of it is read."""

from __future__ import annotations

import hashlib
import socket
import time
from pathlib import Path

import httpx
import numpy as np
from api_support import Api, live_server, upload

from pipeline.cloud import PointCloud, read_cloud, write_cloud


def test_health_needs_no_token(api: Api) -> None:
    r = api.client.get("/api/health")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_me_names_the_token_user(api: Api) -> None:
    for role in ("viewer", "labeller", "operator"):
        assert api.ok("GET", "/api/me", role)["role"] == role


def test_upload_reads_back_facts_and_bytes(api: Api, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    cloud = PointCloud(rng.uniform(-1, 1, (500, 3)), rng.integers(0, 255, (500, 3), np.uint8))
    path = write_cloud(cloud, tmp_path / "small.ply")
    r = upload(api, path)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["points"] == 500
    facts = api.ok("GET", f"/api/clouds/{created['id']}", "viewer")
    assert facts["name"] == "small.ply" and facts["format"] == "ply"
    assert facts["has_rgb"] and not facts["has_normals"]
    assert facts["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert facts["size_bytes"] == path.stat().st_size
    np.testing.assert_allclose(facts["bounds_min"], cloud.xyz.min(axis=0))
    np.testing.assert_allclose(facts["bounds_max"], cloud.xyz.max(axis=0))
    body = api.client.get(f"/api/clouds/{created['id']}/file", headers=api.auth("viewer"))
    assert body.status_code == 200 and body.content == path.read_bytes()
    listed = api.ok("GET", "/api/clouds", "viewer", params={"limit": 1000})
    assert created["id"] in [c["id"] for c in listed["items"]]
    assert listed["total"] >= 1

    # NPZ with normals too
    npz = write_cloud(
        PointCloud(cloud.xyz, None, np.tile([0.0, 0.0, 1.0], (500, 1))), tmp_path / "n.npz"
    )
    r = upload(api, npz)
    assert r.status_code == 201, r.text
    assert api.ok("GET", f"/api/clouds/{r.json()['id']}", "viewer")["has_normals"]


def test_nan_points_are_dropped_and_all_nan_refused(api: Api, tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).uniform(-1, 1, (100, 3))
    xyz[:10] = np.nan
    path = tmp_path / "some_nan.ply"
    path.write_bytes(_ascii_ply(xyz))
    r = upload(api, path)
    assert r.status_code == 201, r.text
    assert r.json()["points"] == 90
    path.write_bytes(_ascii_ply(np.full((5, 3), np.nan)))
    r = upload(api, path, name="all_nan.ply")
    assert r.status_code == 400 and "all_nan.ply" in r.json()["detail"], r.text


def _ascii_ply(xyz: np.ndarray) -> bytes:
    header = f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    return (header + "".join(f"{x} {y} {z}\n" for x, y, z in xyz)).encode()


def test_bad_uploads_are_refused_with_a_reason(api: Api, tmp_path: Path) -> None:
    before = api.ok("GET", "/api/clouds", "viewer")["total"]
    stored = set((api.settings.data / "clouds").glob("*"))

    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a point cloud\n" * 10)
    r = upload(api, junk)
    assert r.status_code == 400 and "junk.ply" in r.json()["detail"], r.text

    wrong = tmp_path / "cloud.txt"
    wrong.write_text("1 2 3\n")
    r = upload(api, wrong)
    assert r.status_code == 415 and ".ply" in r.json()["detail"], r.text

    good = write_cloud(
        PointCloud(np.random.default_rng(0).uniform(size=(1000, 3))), tmp_path / "g.ply"
    )
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(good.read_bytes()[:-2000])
    r = upload(api, truncated)
    assert r.status_code == 400 and "truncated.ply" in r.json()["detail"], r.text

    r = api.client.post("/api/clouds", headers=api.auth("labeller"))
    assert r.status_code == 422 and "file" in r.text

    # nothing of the refused files was kept, and what was stored is still there
    assert api.ok("GET", "/api/clouds", "viewer")["total"] == before
    assert set((api.settings.data / "clouds").glob("*")) == stored
    assert read_cloud(good) is not None


def test_unknown_cloud_is_404(api: Api) -> None:
    for path in ("/api/clouds/999999", "/api/clouds/999999/file"):
        r = api.client.get(path, headers=api.auth("viewer"))
        assert r.status_code == 404 and "cloud 999999 does not exist" in r.json()["detail"]


def _raw_request(port: int, head: bytes, body: bytes = b"") -> tuple[int, bytes]:
    """Send ``head`` and ``body`` over a plain socket; the status and what came back."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head + body)
        data = b""
        while b"\r\n\r\n" not in data or not data.endswith(b"}"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ", 2)[1]), data


def test_a_declared_2_gb_upload_is_refused_before_it_is_read(api: Api) -> None:
    """Through a real server (uvicorn on a socket): the header claims 2 GB, a few bytes follow;
    the answer is 413 at once, with the limit, and the server stays up."""
    with live_server(api.app) as url:
        port = int(url.rsplit(":", 1)[1])
        head = (
            "POST /api/clouds HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Authorization: Bearer {api.tokens['labeller']}\r\n"
            "Content-Type: multipart/form-data; boundary=xyz\r\n"
            f"Content-Length: {2 * 1024**3}\r\n\r\n"
        ).encode()
        t0 = time.perf_counter()
        status, data = _raw_request(port, head, b"--xyz\r\n")
        elapsed = time.perf_counter() - t0
        assert status == 413, data
        assert b"2,147,483,648 bytes" in data and b"STALKBOT_MAX_UPLOAD_BYTES" in data
        assert elapsed < 5
        # a chunked upload (no declared size) is refused too
        head = head.replace(
            f"Content-Length: {2 * 1024**3}".encode(), b"Transfer-Encoding: chunked"
        )
        status, data = _raw_request(port, head, b"5\r\n--xyz\r\n")
        assert status == 411 and b"Content-Length" in data, data
        assert httpx.get(f"{url}/api/health").status_code == 200
