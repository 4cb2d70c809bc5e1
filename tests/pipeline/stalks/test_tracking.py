"""Tracking stalks across overlapping clouds and the row's stalk map (pipeline.stalks.tracking)."""

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.evaluate import Truth, TruthStalk, match_stalks
from pipeline.results import Stalk
from pipeline.stalks.params import TrackParams
from pipeline.stalks.tracking import stalk_map, track_stalks, tracked_stalks


def stalk(x: float, y: float, lean: float = 0.0, r: float | None = 0.01) -> Stalk:
    return Stalk(base=(x, y, 0.0), top=(x + lean * 0.6, y, 0.6), radius=r, score=5)


def test_one_stalk_seen_in_many_clouds_is_one_track() -> None:
    rng = np.random.default_rng(0)
    xs = np.arange(0.0, 3.0, 0.15)  # a row of stalks 15 cm apart
    clouds = []
    for start in np.arange(-0.5, 3.0, 0.25):  # each cloud sees 1 m of row
        seen = xs[(xs >= start) & (xs < start + 1.0)]
        clouds.append([stalk(x + rng.normal(0, 0.004), rng.normal(0, 0.004)) for x in seen])
    tracks = track_stalks(clouds)
    assert len(tracks) == len(xs)
    np.testing.assert_allclose(sorted(float(t.low[0]) for t in tracks), xs, atol=0.006)
    assert all(t.count >= 3 for t in tracks)
    # Merged axes score as the row's truth.
    truth = Truth(
        stalks=[
            TruthStalk(id=i, base=(x, 0, 0), top=(x, 0, 1), radius=0.01, visible_points=100)
            for i, x in enumerate(xs)
        ],
        window_m=(0.05, 0.65),
    )
    s = match_stalks(tracked_stalks(tracks), truth).scores
    assert (s.tp, s.fp, s.fn) == (len(xs), 0, 0)


def test_two_close_stalks_in_one_cloud_stay_apart() -> None:
    clouds = [[stalk(0.0, 0.0), stalk(0.025, 0.0)], [stalk(0.002, 0.0), stalk(0.027, 0.0)]]
    tracks = track_stalks(clouds)
    assert len(tracks) == 2 and [t.count for t in tracks] == [2, 2]


def test_leaning_detections_merge_by_axis_not_base() -> None:
    # The same leaning stalk, reported with different extents in two clouds.
    a = Stalk(base=(0.0, 0.0, 0.0), top=(0.1, 0.0, 0.6))
    b = Stalk(base=(0.05, 0.0, 0.3), top=(0.1, 0.0, 0.6))
    tracks = track_stalks([[a], [b]])
    assert len(tracks) == 1
    merged = tracks[0].stalk(TrackParams())
    assert merged.base[2] == 0.0 and merged.top[2] == 0.6
    assert merged.top[0] == pytest.approx(0.1)


def test_min_observations_drops_single_sightings() -> None:
    tracks = track_stalks(
        [[stalk(0, 0)], [stalk(0, 0), stalk(1, 0)]], TrackParams(min_observations=2)
    )
    assert len(tracks) == 1


def test_horizontal_and_empty_detections() -> None:
    flat = Stalk(base=(0, 0, 0.1), top=(0.5, 0, 0.1))
    assert track_stalks([[], [flat], []]) == []


def test_stalk_map_counts_per_metre_and_diameters() -> None:
    clouds = [[stalk(x, 0.38, r=0.01 + 0.001 * i) for i, x in enumerate(np.arange(0, 2.0, 0.1))]]
    m = stalk_map(track_stalks(clouds), extent_m=(0.0, 2.0))
    assert m.count == 20 and m.per_metre == pytest.approx(10.0)
    assert m.stalks[0].diameter_m == pytest.approx(0.02)
    assert m.mean_diameter_m == pytest.approx(2 * np.mean(0.01 + 0.001 * np.arange(20)))
    assert [s.along_row_m for s in m.stalks] == sorted(s.along_row_m for s in m.stalks)
    assert m.stalks[3].y_m == pytest.approx(0.38)
    empty = stalk_map([])
    assert empty.count == 0 and empty.per_metre == 0.0 and empty.mean_diameter_m is None


def test_params_validation() -> None:
    with pytest.raises(ValidationError):
        TrackParams(low_m=0.5, high_m=0.2)
    p = TrackParams(merge_m=0.05)
    assert TrackParams.model_validate_json(p.model_dump_json()) == p


def test_stalk_map_keeps_the_imaged_row_within_its_extent() -> None:
    near = [stalk(x, 0.38) for x in np.arange(0.0, 2.0, 0.1)]
    far = [stalk(x + 0.05, 1.14) for x in np.arange(0.0, 2.0, 0.3)]
    tracks = track_stalks([near + far])
    m = stalk_map(tracks, extent_m=(0.5, 1.5), row_halfwidth_m=0.25)
    assert all(s.y_m == pytest.approx(0.38) for s in m.stalks)
    assert m.count == 11 and m.per_metre == pytest.approx(11.0)
