"""The row stalk map (pipeline.stalks.rowmap): a twin row's count per metre against its truth,
the map of a synthetic row with a gap, the table and the plot, and the inputs it refuses."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import cv2
import numpy as np
import pytest
from rowmap_support import row_stalks, write_row_dataset

from pipeline.errors import StalkbotError
from pipeline.results import Stalk
from pipeline.stalks.bench import ROW_HALFWIDTH_M
from pipeline.stalks.params import RowMapParams
from pipeline.stalks.rowmap import (
    CSV_COLUMNS,
    RowMap,
    covered_stretches,
    map_from_tracks,
    row_axis,
    row_map,
    windows,
    write_csv,
)
from pipeline.stalks.rowmap_plot import plot_png
from pipeline.stalks.tracking import track_stalks
from pipeline.twin.dataset import load_dataset
from pipeline.twin.generate import generate_dataset

POSES = RowMapParams(stitch="poses")  # the stitching is tested elsewhere; placing is faster


def upright(x: float, y: float = 0.5, r: float = 0.01) -> Stalk:
    return Stalk(base=(x, y, 0.0), top=(x, y, 0.6), radius=r, score=1)


@pytest.mark.slow
def test_a_twin_row_in_two_captures_maps_its_true_count_per_metre(tmp_path: Path) -> None:
    # One twin field (seed, row length), captured twice at successive x, as the robot's
    # captures are: the map combines them in the world frame and counts the imaged row.
    ds = [
        generate_dataset(
            tmp_path / f"capture{i}",
            "flash",
            3,
            frames=7,
            row_length_m=3.0,
            scale=0.2,
            first_frame_x_m=x,
        )
        for i, x in enumerate((0.45, 1.15))
    ]
    m = row_map(ds, POSES)
    assert m.datasets == 2 and m.frames == 14 and len(m.covered) == 1  # one drive, joined
    assert m.length_m == pytest.approx(1.3, abs=0.02)
    o, u = np.array(m.origin_xy), np.array(m.direction_xy)
    assert u[0] > 0.999  # the twin drives along +x
    truth = [s for s in ds[0].truth.stalks if getattr(s, "row", 0) == 0
             and m.covered[0][0] <= (np.array(s.base[:2]) - o) @ u <= m.covered[0][1]]  # fmt: skip
    true_per_metre = len(truth) / m.length_m
    assert m.per_metre == pytest.approx(true_per_metre, rel=0.05), (m.count, len(truth))
    true_mm = 2000 * np.mean([s.radius for s in truth])
    assert m.mean_diameter_mm == pytest.approx(true_mm, rel=0.2)
    assert all(abs(s.lateral_m - 0.5) < ROW_HALFWIDTH_M for s in m.stalks)  # the imaged row


def test_a_synthetic_row_with_a_gap(tmp_path: Path) -> None:
    stalks = row_stalks(2.2, 0.1, gap=(0.8, 1.3))  # stalks every 0.1 m, none in 0.8..1.3
    a = write_row_dataset(tmp_path / "a", np.arange(0.4, 1.05, 0.15), stalks, seed=1)
    b = write_row_dataset(tmp_path / "b", np.arange(1.12, 1.8, 0.15), stalks, seed=2)
    m = row_map([load_dataset(a), load_dataset(b)], POSES.model_copy(update={"bin_m": 0.5}))
    # The cameras passed x 0.4..1.72 (the 0.12 m between the captures joined: one drive); the
    # stalks there, along the row from 0.4.
    seen = [x - 0.4 for x in stalks if 0.4 <= x <= 1.72]
    assert m.count == len(seen) and len(m.covered) == 1
    np.testing.assert_allclose([s.along_m for s in m.stalks], seen, atol=0.005)
    np.testing.assert_allclose([s.lateral_m for s in m.stalks], 0.5, atol=0.005)
    assert all(s.diameter_mm == pytest.approx(20.0, abs=1.0) for s in m.stalks)
    assert m.per_metre == pytest.approx(len(seen) / 1.32, rel=1e-6)
    assert [(g.after_id, g.before_id) for g in m.gaps] == [(4, 5)]
    assert m.gaps[0].length_m == pytest.approx(0.6, abs=0.01)
    assert [b.count for b in m.bins] == [4, 1, 3]  # 0-0.5, 0.5-1.0, 1.0-1.32
    assert sum(b.covered_m for b in m.bins) == pytest.approx(m.length_m)
    s = m.summary()
    assert s["stalks"] == m.count and s["gaps"] == 1 and s["longest_gap_m"] == pytest.approx(0.6)

    # The table: a row per stalk, the columns named, blanks for nothing.
    path = write_csv(m, tmp_path / "map.csv")
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == m.count
    assert (
        float(rows[3]["spacing_m"]) == pytest.approx(0.6, abs=0.01) and rows[-1]["spacing_m"] == ""
    )
    # The plot: a PNG that decodes, written whole.
    png = plot_png(m, tmp_path / "map.png")
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "map.png").read_bytes() == png
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 600
    assert RowMap.model_validate_json(m.model_dump_json()) == m


def test_gaps_bins_and_the_imaged_row_from_tracks() -> None:
    xs = [0.0, 0.1, 0.2, 0.9, 1.0, 1.6, 3.0, 3.1]  # gaps 0.2..0.9 and 1.0..1.6; 1.6..3.0 is
    behind = [upright(0.5, y=1.26)]  # not covered; a stalk of the row behind
    tracks = track_stalks([[upright(x) for x in xs] + behind])
    m = map_from_tracks(tracks, [(0.0, 2.0), (2.9, 3.2)], np.zeros(2), np.array([1.0, 0.0]))
    assert [s.along_m for s in m.stalks] == pytest.approx(xs)
    assert m.length_m == pytest.approx(2.3) and m.count == 8
    assert [(g.start_m, g.end_m) for g in m.gaps] == [(0.2, 0.9), (1.0, 1.6)]
    assert [round(g.length_m, 6) for g in m.gaps] == [0.7, 0.6]
    # Bins of 1 m over 0..3.2: the last one short (0.2 m), joined to the one before.
    assert [(b.start_m, b.end_m, b.count) for b in m.bins] == [
        (0.0, 1.0, 4), (1.0, 2.0, 2), (2.0, 3.2, 2)]  # fmt: skip
    assert m.bins[-1].covered_m == pytest.approx(0.3)
    assert m.bins[-1].per_metre == pytest.approx(2 / 0.3)
    wide = map_from_tracks(tracks, [(0.0, 2.0)], np.zeros(2), np.array([1.0, 0.0]),
                           RowMapParams(row_halfwidth_m=None, min_gap_m=1.0))  # fmt: skip
    assert wide.count == 7 and wide.gaps == []
    empty = map_from_tracks([], [(0.0, 1.0)], np.zeros(2), np.array([1.0, 0.0]))
    assert empty.count == 0 and empty.per_metre == 0.0 and empty.mean_diameter_mm is None
    assert plot_png(empty)[:4] == b"\x89PNG"


def test_the_row_axis_stretches_and_windows() -> None:
    t = np.linspace(0, 2, 9)
    path = np.column_stack([3 - t * 0.6, 1 - t * 0.8])  # driving to -x, -y
    origin, u = row_axis([path])
    np.testing.assert_allclose(u, [-0.6, -0.8], atol=1e-9)
    np.testing.assert_allclose(origin, [3, 1], atol=1e-9)  # where the drive started
    # Two short paths side by side do not turn the axis across the row; one frame each does.
    origin, u = row_axis([np.array([[0.0, 0.0], [0.2, 0.0]]), np.array([[0.3, 0.8], [0.5, 0.8]])])
    np.testing.assert_allclose(u, [1, 0], atol=1e-9)
    np.testing.assert_allclose(origin, [0, 0], atol=1e-9)
    _, u = row_axis([np.array([[0.0, 0.0]]), np.array([[0.0, 2.0]])])
    np.testing.assert_allclose(u, [0, 1], atol=1e-9)
    with pytest.raises(StalkbotError, match="one place"):
        row_axis([np.zeros((4, 2))])
    assert covered_stretches([(2, 3), (0, 1), (0.5, 1.5)]) == [(0, 1.5), (2, 3)]
    assert covered_stretches([(0, 1), (1.1, 2)], join_m=0.15) == [(0, 2)]
    assert windows(7, 5, 2) == [(0, 5), (2, 7)]
    assert windows(8, 5, 2) == [(0, 5), (2, 7), (3, 8)]  # the last frame is not left out
    assert windows(3, 5, 2) == [(0, 3)]
    assert RowMapParams().row_halfwidth_m == ROW_HALFWIDTH_M  # the benchmark's imaged row


def test_inputs_that_are_not_one_row(tmp_path: Path) -> None:
    stalks = row_stalks(1.0, 0.1, None)
    xs = np.arange(0.4, 0.7, 0.1)
    near = load_dataset(write_row_dataset(tmp_path / "near", xs, stalks))
    far = load_dataset(write_row_dataset(tmp_path / "far", xs + 20.0, stalks))
    with pytest.raises(StalkbotError, match=r"leave 19\.\d+ m of the row uncovered"):
        row_map([near, far])
    across = load_dataset(write_row_dataset(tmp_path / "across", xs + 0.2, stalks, lateral_m=0.76))
    with pytest.raises(StalkbotError, match=r"across the row .*not the same row"):
        row_map([near, across])
    twin = {"name": "stalkbot twin", "row_length_m": 3.0}
    t1 = load_dataset(write_row_dataset(tmp_path / "t1", xs, stalks, generator=twin))
    with pytest.raises(StalkbotError, match="a twin field and a recording"):
        row_map([t1, near])
    t2 = write_row_dataset(tmp_path / "t2", xs, stalks, generator=twin)
    manifest = t2 / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"seed": null', '"seed": 5'))
    with pytest.raises(StalkbotError, match="different twin fields"):
        row_map([t1, load_dataset(t2)])
    with pytest.raises(StalkbotError, match="at least one dataset"):
        row_map([])
    bare = load_dataset(write_row_dataset(tmp_path / "bare", xs, []))
    with pytest.raises(StalkbotError, match=r"no stalks found along the 0\.20 m"):
        row_map([bare], POSES)
    with pytest.raises(ValueError, match="unknown parameter set 'nope'"):
        RowMapParams(stalk_set="nope")
    with pytest.raises(ValueError, match="extra"):
        RowMapParams.model_validate({"bin": 2})
