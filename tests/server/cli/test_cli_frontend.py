"""The front-end commands end to end through the ``stalkbot`` executable: outputs, and one-line
errors with exit code 1 for bad input."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from frontend_scenes import drifted, frames, relative_error, scene

from pipeline.cloud import PointCloud, read_cloud, write_cloud

STALKBOT = [sys.executable, "-c", "from server.cli import main; main()"]
ALOE_CROP = np.s_[400:760, 400:880]
"""The rows and columns of the Aloe pair the CLI tests work on (480x360)."""


def run(*args: object, ok: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*STALKBOT, *map(str, args)], capture_output=True, text=True, timeout=300)
    if ok:
        assert proc.returncode == 0, proc.stderr
    else:
        assert proc.returncode == 1, proc.stdout + proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
        assert "Traceback" not in proc.stderr
    return proc


@pytest.fixture(scope="module")
def aloe_crop(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 480x360 crop of the real Aloe pair (same rows and columns in both views)."""
    out = tmp_path_factory.mktemp("aloe")
    paths = []
    for side in ("L", "R"):
        img = cv2.imread(str(shared_data / "stereo_aloe" / f"aloe{side}.jpg"))
        path = out / f"aloe{side}.png"
        cv2.imwrite(str(path), img[ALOE_CROP])
        paths.append(path)
    return paths[0], paths[1]


def test_calibrate_real_pairs(shared_data: Path, tmp_path: Path) -> None:
    folder = shared_data / "stereo_aloe" / "calib_pairs"
    out = tmp_path / "calib.json"
    proc = run(
        "calibrate",
        "--left",
        folder / "left*.jpg",
        "--right",
        folder / "right*.jpg",
        "--board",
        "9x6",
        "--square",
        "1.0",
        "--out",
        out,
    )
    rms = float(proc.stdout.split("RMS reprojection error: ")[1].split()[0])
    assert rms < 1.0
    assert json.loads(out.read_text())["image_size"] == [640, 480]
    err = run(
        "calibrate",
        "--left",
        folder / "nothing*.jpg",
        "--right",
        folder / "right*.jpg",
        "--out",
        out,
        ok=False,
    )
    assert "matches no files" in err.stderr
    assert (
        "must be COLSxROWS"
        in run(
            "calibrate",
            "--left",
            folder / "left*.jpg",
            "--right",
            folder / "right*.jpg",
            "--board",
            "nine",
            "--out",
            out,
            ok=False,
        ).stderr
    )


def test_stereo_disparity_and_cloud(
    aloe_crop: tuple[Path, Path], tmp_path: Path, shared_data: Path
) -> None:
    left, right = aloe_crop
    disp_path = tmp_path / "disp.npy"
    run(
        "stereo",
        "disparity",
        left,
        right,
        "--out",
        disp_path,
        "--num-disparities",
        "256",
        "--block-size",
        "5",
    )
    disp = np.load(disp_path)
    assert disp.dtype == np.float32 and disp.shape == (360, 480)
    # Against the pair's true disparity (aloeGT.png, 0 = unknown), on the pixels whose true
    # match lies inside the right crop (columns left of their disparity have none). Measured:
    # 79.5 % of them matched, median error 0.31 px, 5.9 % off by more than 2 px.
    gt = cv2.imread(str(shared_data / "stereo_aloe" / "aloeGT.png"), cv2.IMREAD_GRAYSCALE)
    gt = gt[ALOE_CROP].astype(np.float32)
    matchable = (gt > 0) & (np.arange(gt.shape[1])[None, :] >= gt)
    valid = matchable & np.isfinite(disp)
    err = np.abs(disp[valid] - gt[valid])
    assert valid.sum() / matchable.sum() >= 0.75
    assert np.median(err) < 0.5 and (err > 2).mean() <= 0.08
    checked_path = tmp_path / "checked.npy"
    run("stereo", "disparity", left, right, "--out", checked_path, "--lr-check")
    checked = np.load(checked_path)
    # The LR check only removes pixels.
    assert np.isfinite(checked).sum() < np.isfinite(disp).sum()
    assert not (np.isfinite(checked) & ~np.isfinite(disp)).any()
    calib = tmp_path / "manifest.json"
    k = [[800.0, 0, 240], [0, 800.0, 180], [0, 0, 1]]
    calib.write_text(
        json.dumps({"calibration": {"K": k, "baseline_m": 0.1, "width": 480, "height": 360}})
    )
    cloud_path = tmp_path / "cloud.ply"
    run("stereo", "cloud", left, right, "--calib", calib, "--out", cloud_path)
    cloud = read_cloud(cloud_path)
    assert cloud.rgb is not None and len(cloud) > 50_000
    z = np.median(cloud.xyz[:, 2])
    assert z == pytest.approx(800 * 0.1 / np.nanmedian(disp), rel=0.05)


def test_stereo_bad_input(aloe_crop: tuple[Path, Path], tmp_path: Path, shared_data: Path) -> None:
    left, right = aloe_crop
    small = shared_data / "stereo_aloe" / "calib_pairs" / "left01.jpg"
    out = tmp_path / "d.npy"
    assert (
        "differ in size" in run("stereo", "disparity", left, small, "--out", out, ok=False).stderr
    )
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG broken")
    assert (
        "not a readable image"
        in run("stereo", "disparity", junk, right, "--out", out, ok=False).stderr
    )
    calib = tmp_path / "cam.json"
    calib.write_text(
        json.dumps(
            {
                "K": [[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]],
                "baseline_m": 0.1,
                "image_size": [640, 480],
            }
        )
    )
    err = run(
        "stereo", "cloud", left, right, "--calib", calib, "--out", tmp_path / "c.ply", ok=False
    ).stderr
    assert "480x360" in err and "640x480" in err
    assert not out.exists() and not (tmp_path / "c.ply").exists()


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], np.ndarray, Path]:
    rng = np.random.default_rng(11)
    clouds, poses = frames(rng, scene(rng, n_ground=30_000, n_stalks=12), n=3)
    out = tmp_path_factory.mktemp("frames")
    paths = [write_cloud(c, out / f"f{i}.ply") for i, c in enumerate(clouds)]
    odo = out / "odometry.json"
    odo.write_text(json.dumps(drifted(rng, poses, 0.02, 1.0).tolist()))
    return paths, poses, odo


def test_stitch_with_odometry(frame_files, tmp_path: Path) -> None:
    paths, poses, odo = frame_files
    out, poses_out = tmp_path / "stitched.ply", tmp_path / "poses.json"
    proc = run("stitch", *paths, "--odometry", odo, "--out", out, "--poses-out", poses_out)
    assert proc.stdout.count("fitness") == 2
    est = np.asarray(json.loads(poses_out.read_text()))
    assert est.shape == (3, 4, 4)
    truth_rel = np.linalg.inv(poses[0]) @ poses[2]
    est_rel = np.linalg.inv(est[0]) @ est[2]
    assert np.linalg.norm(truth_rel[:3, 3] - est_rel[:3, 3]) < 0.005
    assert len(read_cloud(out)) == sum(len(read_cloud(p)) for p in paths)


def test_stitch_bad_odometry(frame_files, tmp_path: Path) -> None:
    paths, poses, _ = frame_files
    bad = tmp_path / "odo.json"
    bad.write_text(json.dumps(poses[:2].tolist()))
    out = tmp_path / "s.ply"
    err = run("stitch", *paths, "--odometry", bad, "--out", out, ok=False).stderr
    assert "2 poses but 3 frames" in err
    skew = poses.copy()
    skew[1, 0, 0] = 2.0
    bad.write_text(json.dumps(skew.tolist()))
    assert "not a rigid" in run("stitch", *paths, "--odometry", bad, "--out", out, ok=False).stderr
    assert not out.exists()


def test_level(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    world = scene(rng, n_ground=20_000, n_stalks=5)
    tilt = np.eye(4)
    tilt[:3, :3] = cv2.Rodrigues(np.array([0.2, -0.1, 0.3]))[0]
    src = write_cloud(world.transformed(tilt), tmp_path / "in.ply")
    out, t_out = tmp_path / "out.ply", tmp_path / "t.json"
    run("level", src, "--out", out, "--transform-out", t_out, "--up", "0,0,1")
    levelled = read_cloud(out)
    ground = levelled.xyz[(levelled.rgb == world.rgb[0]).all(axis=1)]
    assert abs(np.median(ground[:, 2])) < 0.01
    t = np.asarray(json.loads(t_out.read_text()))
    assert t.shape == (4, 4)
    flat = write_cloud(PointCloud(rng.normal(size=(500, 3))), tmp_path / "blob.ply")
    assert "no ground plane" in run("level", flat, "--out", out, ok=False).stderr
    assert "--up must be" in run("level", src, "--out", out, "--up", "0,0,0", ok=False).stderr


@pytest.mark.slow
def test_bench_frontend_prints_every_stage(shared_data: Path) -> None:
    from server.cli.bench import REPO_DATA

    assert shared_data == REPO_DATA  # where the bench looks for the real Aloe pair
    proc = run("bench", "frontend", "--runs", "1", "--level-frames", "1", "--noisy-scenes", "1")
    assert proc.returncode == 0, proc.stderr
    assert "stitch real-stereo noise, 1 S7 scenes" in proc.stdout
    assert "odometry alone" in proc.stdout
    for stage in (
        "SGBM default, twin flash",
        "SOR (k 10, 1 std)",
        "levelling, 1 flash frames (seeds 100-100)",
        "stitch 5 x 200k, with odometry",
        "stitch 5 x 200k, from identity",
    ):
        assert stage in proc.stdout, stage
    assert "1 of 1 under 0.5 deg" in proc.stdout
    aloe = next(line for line in proc.stdout.splitlines() if line.startswith("SGBM default (3way"))
    coverage = float(aloe.split("coverage ")[1].split(" %")[0])
    assert coverage >= 75.0
    assert "SGBM with LR check" in proc.stdout


@pytest.fixture(scope="module")
def noisy_mast_frames(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[list[Path], Path, np.ndarray]:
    """Five S7 frames with what real stereo carries (0.35 px, 2 % mismatched pixels, sparse
    dark background points) and odometry drifting about 3 cm / 1 deg by the fifth frame, as
    files: the clouds, the odometry JSON and the true poses."""
    from pipeline.twin import generate_dataset
    from pipeline.twin.params import NoiseParams, OdometryParams, TwinParams

    root = tmp_path_factory.mktemp("mast")
    params = TwinParams(noise=NoiseParams.real_stereo(), odometry=OdometryParams.rough())
    ds = generate_dataset(root / "s7", "s7", 4, frames=5, scale=0.5, stereo=False, params=params)
    paths = [write_cloud(f.cloud(), root / f"frame{f.index}.ply") for f in ds.frames]
    odo = root / "odometry.json"
    odo.write_text(json.dumps([f.odometry.tolist() for f in ds.frames]))
    return paths, odo, np.array([f.pose for f in ds.frames])


def test_stitch_noisy_mast_frames_within_5_mm_and_half_a_degree(noisy_mast_frames, tmp_path):
    paths, odo, truth = noisy_mast_frames
    odometry = np.asarray(json.loads(odo.read_text()))
    drift_m, drift_deg = relative_error(
        np.linalg.inv(truth[0]) @ truth[-1], np.linalg.inv(odometry[0]) @ odometry[-1]
    )
    assert drift_m > 0.025 and drift_deg > 0.5  # the odometry alone is centimetres off
    out, poses_out = tmp_path / "stitched.ply", tmp_path / "poses.json"
    proc = run(
        "stitch", *paths, "--odometry", odo, "--out", out, "--poses-out", poses_out, "--strict"
    )
    assert proc.stdout.count(": ICP, fitness") == 4 and "warning" not in proc.stderr
    est = np.asarray(json.loads(poses_out.read_text()))
    for i in range(1, len(truth)):
        t_m, r_deg = relative_error(
            np.linalg.inv(truth[0]) @ truth[i], np.linalg.inv(est[0]) @ est[i]
        )
        assert t_m <= 0.005 and r_deg <= 0.5, (i, t_m, r_deg)


def test_stitch_that_keeps_its_odometry_warns_or_fails_when_strict(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    # Two clouds with nothing in common: ICP cannot improve on the odometry.
    a = write_cloud(
        PointCloud(
            rng.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 0.9], (4000, 3)),
            np.full((4000, 3), 120, np.uint8),
        ),
        tmp_path / "a.ply",
    )
    b = write_cloud(
        PointCloud(
            rng.uniform([2.0, -0.3, 0.4], [2.6, 0.3, 0.9], (4000, 3)),
            np.full((4000, 3), 120, np.uint8),
        ),
        tmp_path / "b.ply",
    )
    odo = tmp_path / "odo.json"
    odo.write_text(json.dumps([np.eye(4).tolist(), np.eye(4).tolist()]))
    out = tmp_path / "s.ply"
    proc = run("stitch", a, b, "--odometry", odo, "--out", out)
    assert "kept odometry" in proc.stdout
    assert proc.stderr.startswith("warning: kept the start pose for 1 of 1 pairs: b.ply -> a.ply")
    assert out.is_file()
    out.unlink()
    err = run("stitch", a, b, "--odometry", odo, "--out", out, "--strict", ok=False).stderr
    assert err.startswith("error: kept the start pose") and "--strict" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
