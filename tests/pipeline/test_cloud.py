"""PointCloud: the container, round trips through every format, and every bad-file case."""

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.cloud import (
    NonFinitePointsWarning,
    PointCloud,
    atomic_write,
    parse_vector,
    read_cloud,
    write_cloud,
)
from pipeline.errors import InputFileError, StalkbotError


def make_cloud(n: int = 500, seed: int = 0, rgb: bool = True, normals: bool = True) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * [1.0, 2.0, 0.5] + [10.0, -3.0, 1.0]
    col = rng.integers(0, 256, size=(n, 3), dtype=np.uint8) if rgb else None
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return PointCloud(xyz, col, nrm if normals else None)


# --- the container ----------------------------------------------------------------------------


def test_container_validates_shapes() -> None:
    with pytest.raises(ValueError, match="shape"):
        PointCloud(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="rgb"):
        PointCloud(np.zeros((4, 3)), rgb=np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="normals"):
        PointCloud(np.zeros((4, 3)), normals=np.zeros((4, 2)))


def test_float_colours_in_unit_range_become_uint8() -> None:
    c = PointCloud(np.zeros((2, 3)), rgb=np.array([[0.0, 0.5, 1.0], [1.0, 1.0, 1.0]]))
    assert c.rgb is not None and c.rgb.dtype == np.uint8
    assert c.rgb.tolist() == [[0, 128, 255], [255, 255, 255]]


def test_select_transform_concatenate() -> None:
    c = make_cloud(10)
    sub = c.select(np.array([1, 3, 5]))
    assert len(sub) == 3
    assert np.array_equal(sub.xyz, c.xyz[[1, 3, 5]])
    assert sub.rgb is not None and c.rgb is not None
    assert np.array_equal(sub.rgb, c.rgb[[1, 3, 5]])
    masked = c.select(c.xyz[:, 0] > 10.0)
    assert len(masked) == int((c.xyz[:, 0] > 10.0).sum())

    angle = 0.3
    t = np.eye(4)
    t[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    t[:3, 3] = [1.0, 2.0, 3.0]
    moved = c.transformed(t)
    assert np.allclose(moved.xyz, c.xyz @ t[:3, :3].T + t[:3, 3])
    assert moved.normals is not None and c.normals is not None
    assert np.allclose(np.linalg.norm(moved.normals, axis=1), 1.0)
    back = moved.transformed(np.linalg.inv(t))
    assert np.allclose(back.xyz, c.xyz)

    both = PointCloud.concatenate([c, make_cloud(5, seed=1)])
    assert len(both) == 15 and both.rgb is not None
    mixed = PointCloud.concatenate([c, make_cloud(5, rgb=False)])
    assert mixed.rgb is None and mixed.normals is not None
    assert len(PointCloud.concatenate([])) == 0


def test_open3d_round_trip() -> None:
    c = make_cloud(50)
    back = PointCloud.from_open3d(c.to_open3d())
    assert np.allclose(back.xyz, c.xyz)
    assert back.rgb is not None and c.rgb is not None
    assert np.array_equal(back.rgb, c.rgb)
    assert back.normals is not None
    assert np.allclose(back.normals, c.normals)  # type: ignore[arg-type]


# --- round trips ------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npz"])
@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("fields", [(True, True), (True, False), (False, True), (False, False)])
def test_round_trip(tmp_path: Path, suffix: str, binary: bool, fields: tuple[bool, bool]) -> None:
    c = make_cloud(300, rgb=fields[0], normals=fields[1])
    path = write_cloud(c, tmp_path / f"cloud{suffix}", binary=binary)
    r = read_cloud(path)
    assert len(r) == len(c)
    # float32 coordinates near the origin (FLOAT32_SAFE_M); NPZ keeps float64.
    tol = 0.0 if suffix == ".npz" else 1e-5
    assert np.allclose(r.xyz, c.xyz, atol=tol, rtol=0.0)
    assert (r.rgb is None) == (c.rgb is None)
    if c.rgb is not None:
        assert np.array_equal(r.rgb, c.rgb)  # type: ignore[arg-type]
    assert (r.normals is None) == (c.normals is None)
    if c.normals is not None:
        assert np.allclose(r.normals, c.normals, atol=1e-6)  # type: ignore[arg-type]
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


def test_reads_files_written_by_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    c = make_cloud(200)
    for name, kwargs in [
        ("a.ply", {"write_ascii": True}),
        ("b.ply", {}),
        ("c.pcd", {"write_ascii": True}),
        ("d.pcd", {}),
        ("e.pcd", {"compressed": True}),
    ]:
        o3d.io.write_point_cloud(str(tmp_path / name), c.to_open3d(), **kwargs)
        r = read_cloud(tmp_path / name)
        assert np.allclose(r.xyz, c.xyz, atol=1e-5), name
        assert r.rgb is not None and np.abs(r.rgb.astype(int) - c.rgb).max() <= 1, name  # type: ignore[operator]


def test_written_ply_is_read_by_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    c = make_cloud(100)
    write_cloud(c, tmp_path / "x.ply")
    pcd = o3d.io.read_point_cloud(str(tmp_path / "x.ply"))
    assert np.allclose(np.asarray(pcd.points), c.xyz)


def test_far_clouds_keep_double_precision(tmp_path: Path) -> None:
    c = make_cloud(50)
    far = PointCloud(c.xyz + np.array([250_000.0, 4_100_000.0, 300.0]))  # UTM-sized coordinates
    for suffix in (".ply", ".pcd"):
        r = read_cloud(write_cloud(far, tmp_path / f"far{suffix}"))
        assert np.array_equal(r.xyz, far.xyz), suffix
    assert b"property double x" in (tmp_path / "far.ply").read_bytes()[:300]
    assert b"property float x" in write_cloud(c, tmp_path / "near.ply").read_bytes()[:300]


def test_big_endian_ply_and_extra_elements(tmp_path: Path) -> None:
    xyz = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], dtype=">f4")
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 2\n"
        "property float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    p = tmp_path / "be.ply"
    p.write_bytes(header.encode() + xyz.tobytes() + b"\x03" + np.arange(3, dtype=">i4").tobytes())
    assert np.allclose(read_cloud(p).xyz, xyz.astype(np.float64))

    ascii_ply = tmp_path / "faces.ply"
    ascii_ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    assert len(read_cloud(ascii_ply)) == 3


# --- bad files --------------------------------------------------------------------------------


def test_missing_file_named(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match=r"nope\.ply: no such file"):
        read_cloud(tmp_path / "nope.ply")


def test_directory_and_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="directory"):
        read_cloud(tmp_path)
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(InputFileError, match="unknown point cloud format"):
        read_cloud(tmp_path / "x.xyz")


def test_empty_cloud(tmp_path: Path) -> None:
    for suffix in (".ply", ".pcd", ".npz"):
        p = write_cloud(PointCloud(np.empty((0, 3))), tmp_path / f"empty{suffix}")
        with pytest.raises(InputFileError, match="no points"):
            read_cloud(p)


def test_not_a_ply(tmp_path: Path) -> None:
    p = tmp_path / "junk.ply"
    p.write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputFileError, match="not a PLY file"):
        read_cloud(p)


def test_truncated_header(tmp_path: Path) -> None:
    p = tmp_path / "t.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n")
    with pytest.raises(InputFileError, match="truncated header"):
        read_cloud(p)


@pytest.mark.parametrize(
    ("header", "message"),
    [
        ("format nonsense 1.0\nelement vertex 1\n", "bad format"),
        ("format ascii 1.0\nelement vertex many\n", "bad element"),
        ("format ascii 1.0\nelement vertex 1\nproperty quaternion x\n", "bad property"),
        ("format ascii 1.0\nbanana\n", "unknown line"),
        ("element vertex 1\nproperty float x\n", "no format"),
    ],
)
def test_malformed_ply_header(tmp_path: Path, header: str, message: str) -> None:
    p = tmp_path / "m.ply"
    p.write_text("ply\n" + header + "end_header\n0 0 0\n")
    with pytest.raises(InputFileError, match=message):
        read_cloud(p)


def test_missing_xyz(tmp_path: Path) -> None:
    p = tmp_path / "noz.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "end_header\n1 2\n"
    )
    with pytest.raises(InputFileError, match="lacks z"):
        read_cloud(p)
    q = tmp_path / "noz.pcd"
    q.write_text(
        "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\n"
        "POINTS 1\nDATA ascii\n1 2\n"
    )
    with pytest.raises(InputFileError, match="no z field"):
        read_cloud(q)
    z = tmp_path / "noxyz.npz"
    np.savez(z, points=np.zeros((3, 3)))
    with pytest.raises(InputFileError, match="no 'xyz'"):
        read_cloud(z)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("binary", [True, False])
def test_truncated_body(tmp_path: Path, suffix: str, binary: bool) -> None:
    p = write_cloud(make_cloud(100), tmp_path / f"full{suffix}", binary=binary)
    data = p.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) - len(data) // 3])
    with pytest.raises(InputFileError, match="truncated"):
        read_cloud(cut)


def test_corrupt_npz(tmp_path: Path) -> None:
    p = tmp_path / "bad.npz"
    p.write_bytes(b"PK\x03\x04 definitely not a zip")
    with pytest.raises(InputFileError, match=r"bad\.npz"):
        read_cloud(p)


def test_non_finite_points_dropped_with_count(tmp_path: Path) -> None:
    c = make_cloud(10)
    xyz = c.xyz.copy()
    xyz[2, 0] = np.nan
    xyz[7, 2] = np.inf
    p = write_cloud(PointCloud(xyz, c.rgb, c.normals), tmp_path / "nan.ply")
    with pytest.warns(NonFinitePointsWarning, match="dropped 2 of 10"):
        r = read_cloud(p)
    assert len(r) == 8
    assert np.allclose(r.xyz, np.delete(c.xyz, [2, 7], axis=0))


def test_all_non_finite_is_an_error(tmp_path: Path) -> None:
    p = write_cloud(PointCloud(np.full((4, 3), np.nan)), tmp_path / "allnan.npz")
    with pytest.raises(InputFileError, match="all 4 points"):
        read_cloud(p)


def test_finite_cloud_reads_without_warning(tmp_path: Path) -> None:
    p = write_cloud(make_cloud(10), tmp_path / "ok.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the read
        assert len(read_cloud(p)) == 10


# --- atomic writes ----------------------------------------------------------------------------


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_write(target) as f:
        f.write(b"half of it")
        raise RuntimeError("crash mid-write")
    assert not target.exists()
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "keep.ply"
    write_cloud(make_cloud(5), target)
    before = target.read_bytes()
    with pytest.raises(RuntimeError), atomic_write(target) as f:
        f.write(b"x")
        raise RuntimeError("boom")
    assert target.read_bytes() == before


def test_write_errors_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(StalkbotError, match="does not exist"):
        write_cloud(make_cloud(3), tmp_path / "no" / "such" / "dir.ply")
    with pytest.raises(StalkbotError, match="unknown point cloud format"):
        write_cloud(make_cloud(3), tmp_path / "x.obj")


def test_parse_vector() -> None:
    assert parse_vector("0,0,1").tolist() == [0.0, 0.0, 1.0]
    assert parse_vector(" 1 2 3 ").tolist() == [1.0, 2.0, 3.0]
    for bad in ("1,2", "a,b,c", "1,2,nan"):
        with pytest.raises(StalkbotError, match="three"):
            parse_vector(bad, "--up")
