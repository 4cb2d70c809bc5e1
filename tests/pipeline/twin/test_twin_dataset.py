"""Twin datasets end to end: determinism, on-disk format, truth, labels, stereo accuracy."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cloud import PointCloud
from pipeline.errors import Cancelled, InputFileError, StalkbotError
from pipeline.evaluate import Truth, distance_to_segments
from pipeline.frontend.params import SgbmParams
from pipeline.progress import CancelToken
from pipeline.twin import (
    PROFILES,
    FieldParams,
    TwinParams,
    first_frame_range_m,
    generate_dataset,
    load_dataset,
    regrow_field,
    stalk_id_from_label,
)
from pipeline.twin.generate import apply_variation
from pipeline.twin.quality import matcher_for, stereo_depth_error


@pytest.fixture(scope="module")
def flash(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("twin") / "flash"
    generate_dataset(out, "flash", 3, frames=2, scale=0.25)
    return out


def small(out: Path, seed: int, **kw: object) -> Path:
    generate_dataset(out, "s7", seed, frames=2, scale=0.15, stereo=False, **kw)  # type: ignore[arg-type]
    return out


def files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.mark.slow
def test_same_seed_gives_identical_files_other_seed_differs(tmp_path: Path) -> None:
    a = files(small(tmp_path / "a", 5))
    b = files(small(tmp_path / "b", 5))
    c = files(small(tmp_path / "c", 6))
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]
    assert a["truth.json"] != c["truth.json"]
    assert a["frames/0000_cloud.ply"] != c["frames/0000_cloud.ply"]


@pytest.mark.slow
def test_manifest_and_frames_round_trip(flash: Path) -> None:
    ds = load_dataset(flash)
    raw = json.loads((flash / "manifest.json").read_text())
    assert raw["format_version"] == 1 and raw["profile"] == "flash" and raw["seed"] == 3
    assert set(raw["frames"][0]) >= {
        "left",
        "right",
        "cloud",
        "pose",
        "odometry",
        "labels",
        "depth",
        "label_image",
        "stereo_cloud",
    }
    assert ds.manifest.model_dump(mode="json") == type(ds.manifest).model_validate_json(
        ds.manifest.model_dump_json()
    ).model_dump(mode="json")
    c = ds.calibration
    assert c.K.shape == (3, 3) and c.Q.shape == (4, 4) and c.baseline_m == 0.12
    assert (c.width, c.height) == (844, 676)
    assert len(ds.frames) == 2
    f = ds.frames[1]
    assert f.pose.shape == (4, 4) and np.allclose(f.pose[:3, :3] @ f.pose[:3, :3].T, np.eye(3))
    assert f.pose[0, 3] - ds.frames[0].pose[0, 3] == pytest.approx(0.1, abs=0.01)
    assert f.left_image().shape == (676, 844, 3) and f.right_image().dtype == np.uint8
    cloud = f.cloud()
    lab = f.labels()
    assert lab.dtype == np.int32 and lab.shape == (len(cloud),)
    assert cloud.rgb is not None
    assert f.depth().shape == (676, 844) and f.label_image().shape == (676, 844)
    sc = f.stereo_cloud()
    assert isinstance(sc, PointCloud) and len(sc) > 0.3 * len(cloud)


@pytest.mark.slow
def test_truth_fields_and_visible_points(flash: Path) -> None:
    ds = load_dataset(flash)
    t = Truth.read(flash / "truth.json")
    assert t == ds.truth
    assert t.frame == "world" and t.window_m is not None and t.window_m[1] > 0.5
    s0 = t.stalks[0].model_dump()
    assert {"plant", "row", "height_m", "rind_strength_n", "visible_points_per_frame"} <= set(s0)
    strengths = np.array([s.model_dump()["rind_strength_n"] for s in t.stalks])
    assert (strengths > 0).all() and 60 < strengths.mean() < 92
    radii = np.array([s.radius for s in t.stalks])
    assert (radii >= 0.0075).all() and (radii <= 0.0175).all()  # mature: 20-35 mm diameter
    counts = np.zeros(len(t.stalks), int)
    for f in ds.frames:
        sid = stalk_id_from_label(f.labels())
        counts += np.bincount(sid[sid >= 0], minlength=len(t.stalks))
    assert [s.visible_points for s in t.stalks] == counts.tolist()
    assert sum(s.visible_points >= t.min_visible_points for s in t.stalks) >= 5


@pytest.mark.slow
def test_stalk_points_lie_on_their_stalks(flash: Path) -> None:
    ds = load_dataset(flash)
    t = ds.truth
    f = ds.frames[0]
    world = f.cloud().transformed(f.pose)
    sid = stalk_id_from_label(f.labels())
    by_id = {s.id: s for s in t.stalks}
    for i in np.unique(sid[sid >= 0])[:10]:
        pts = world.xyz[sid == i]
        s = by_id[int(i)]
        d = distance_to_segments(pts, [s.base], [s.top])[:, 0]
        # Noise grows with depth; the median point is on the surface within a few mm.
        assert abs(np.median(d) - s.radius) < 0.004 + 0.1 * s.radius


@pytest.mark.slow
def test_sgbm_depth_within_2_percent_on_stalk_pixels(flash: Path) -> None:
    ds = load_dataset(flash)
    assert isinstance(matcher_for(ds), SgbmParams)
    err = stereo_depth_error(ds, 0)
    assert err.pixels > 5000
    assert err.valid_fraction > 0.5
    assert err.median_rel < 0.02


def test_variation_changes_parameters_by_seed() -> None:
    a = apply_variation(TwinParams(), np.random.default_rng(1))
    b = apply_variation(TwinParams(), np.random.default_rng(2))
    assert a.field.leaf_probability != b.field.leaf_probability
    assert a.render.flash_gain != b.render.flash_gain
    assert not a.variation.enabled
    fixed = TwinParams(variation={"enabled": False})
    assert apply_variation(fixed, np.random.default_rng(1)) == fixed


def test_params_validate_and_round_trip() -> None:
    p = TwinParams()
    assert TwinParams.model_validate_json(p.model_dump_json()) == p
    with pytest.raises(ValueError, match="plant_spacing_min_m"):
        FieldParams(plant_spacing_min_m=0.2, plant_spacing_max_m=0.1)


@pytest.mark.slow
def test_corrupt_or_missing_manifest_names_the_file(flash: Path, tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="no such"):
        load_dataset(tmp_path / "nothing")
    broken = tmp_path / "broken"
    shutil.copytree(flash, broken)
    m = broken / "manifest.json"
    m.write_text("{not json")
    with pytest.raises(InputFileError, match=r"manifest.json.*not valid JSON"):
        load_dataset(broken)
    data = json.loads((flash / "manifest.json").read_text())
    data["frames"][0]["pose"] = [[1, 0], [0, 1]]
    m.write_text(json.dumps(data))
    with pytest.raises(InputFileError, match=r"manifest.json.*frames\.0\.pose"):
        load_dataset(broken)
    data = json.loads((flash / "manifest.json").read_text())
    (broken / data["frames"][1]["cloud"]).unlink()
    m.write_text(json.dumps(data))
    with pytest.raises(InputFileError, match="frame 1 lists cloud"):
        load_dataset(broken)


@pytest.mark.slow
def test_real_recording_manifest_without_twin_parts_loads(flash: Path, tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    shutil.copytree(flash, rec)
    data = json.loads((rec / "manifest.json").read_text())
    for fr in data["frames"]:
        for key in ("labels", "depth", "label_image", "stereo_cloud", "odometry"):
            fr.pop(key)
    data.pop("truth")
    data["seed"] = None
    (rec / "manifest.json").write_text(json.dumps(data))
    ds = load_dataset(rec)
    f = ds.frames[0]
    assert f.stereo_cloud() is None and f.depth() is None and f.odometry is None
    assert len(f.cloud()) > 0
    with pytest.raises(InputFileError, match="no truth"):
        _ = ds.truth


def test_cancel_leaves_nothing_behind(tmp_path: Path) -> None:
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        generate_dataset(tmp_path / "out", "s7", 1, frames=1, scale=0.1, cancel=token)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments(tmp_path: Path) -> None:
    for kw, msg in (
        ({"profile": "kinect"}, "unknown profile"),
        ({"seed": -1}, "seed"),
        ({"frames": 0}, "frames"),
        ({"scale": 0.0}, "scale"),
        ({"scale": 1.5}, "scale"),
    ):
        args = {"profile": "s7", "seed": 1, "frames": 1, "scale": 0.1, **kw}
        with pytest.raises(StalkbotError, match=msg):
            generate_dataset(tmp_path / "out", **args)  # type: ignore[arg-type]
    with pytest.raises(StalkbotError, match="too short"):
        generate_dataset(tmp_path / "out", "s7", 1, frames=50, row_length_m=1.0, scale=0.1)
    assert list(tmp_path.iterdir()) == []


def test_long_row_traversal(tmp_path: Path) -> None:
    ds = generate_dataset(
        tmp_path / "row", "s7", 2, frames=12, row_length_m=4.0, scale=0.05, stereo=False
    )
    xs = np.array([f.pose[0, 3] for f in ds.frames])
    assert np.allclose(np.diff(xs), 0.1, atol=0.015)  # the mast shakes a few mm
    bases = np.array([s.base for s in ds.truth.stalks])
    assert bases[:, 0].min() < 0.2 and bases[:, 0].max() > 3.8
    assert {s.model_dump()["row"] for s in ds.truth.stalks} == {0, 1}
    odo = np.array([f.odometry[:3, 3] for f in ds.frames])
    true = np.array([f.pose[:3, 3] for f in ds.frames])
    assert 0 < np.linalg.norm(odo[-1] - true[-1]) < 0.05


def test_frames_anywhere_along_one_field(tmp_path: Path) -> None:
    """The same seed and row length grow the same field wherever its frames are taken, and
    the field grows again from a dataset's manifest, leaves included."""
    kw = {"frames": 2, "row_length_m": 3.0, "scale": 0.05, "stereo": False}
    a = generate_dataset(tmp_path / "a", "s7", 4, **kw)  # type: ignore[arg-type]
    b = generate_dataset(tmp_path / "b", "s7", 4, first_frame_x_m=0.7, **kw)  # type: ignore[arg-type]
    assert b.frames[0].pose[0, 3] == pytest.approx(0.7, abs=0.01)
    assert a.frames[0].pose[0, 3] > 1.0
    assert [s.base for s in a.truth.stalks] == [s.base for s in b.truth.stalks]
    again = regrow_field(b)
    assert [tuple(s.base.tolist()) for s in again.stalks] == [s.base for s in b.truth.stalks]
    assert again.leaves and again.x_range_m == (0.0, 3.0)
    lo, hi = first_frame_range_m(PROFILES["s7"], 2, 3.0)
    assert 0.0 < lo < 0.7 < hi < 3.0
    for x, row in ((hi + 0.01, 3.0), (lo - 0.01, 3.0), (1.0, None)):
        with pytest.raises(StalkbotError, match="first frame"):
            generate_dataset(tmp_path / "c", "s7", 4, frames=2, row_length_m=row, scale=0.05,
                             first_frame_x_m=x)  # fmt: skip
    assert not (tmp_path / "c").exists()
