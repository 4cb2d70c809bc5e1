"""Scoring: the thesis's own tables, the matching rule on hand-made cases, grasp points."""

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputFileError
from pipeline.evaluate import (
    MatchParams,
    Scores,
    Truth,
    TruthStalk,
    distance_to_segments,
    match_stalks,
    score_grasp_points,
)
from pipeline.results import DetectionResult, GraspPoint, Stalk


def truth_of(*stalks: tuple[float, float, float], visible: int = 500) -> Truth:
    """Vertical truth stalks at (x, y) with the given radius, 0-1 m tall."""
    return Truth(
        window_m=(0.0, 1.0),
        stalks=[
            TruthStalk(id=i, base=(x, y, 0.0), top=(x, y, 1.0), radius=r, visible_points=visible)
            for i, (x, y, r) in enumerate(stalks)
        ],
    )


def stalk_at(x: float, y: float, lean_x: float = 0.0, z0: float = 0.0, z1: float = 1.0) -> Stalk:
    return Stalk(base=(x, y, z0), top=(x + lean_x * (z1 - z0), y, z1), radius=0.01)


def test_thesis_table_6_2_discrete() -> None:
    s = Scores.from_counts(1358, 73, 1283)
    assert round(s.precision, 2) == 0.95
    assert round(s.recall, 2) == 0.51
    assert round(s.f1, 2) == 0.67


def test_thesis_table_6_3_continuous() -> None:
    s = Scores.from_counts(446, 31, 135)
    # 446 / 477 = 0.935: the thesis truncated this one to 0.93 where it rounded the others.
    assert s.precision == pytest.approx(0.935, abs=5e-4)
    assert math.floor(s.precision * 100) / 100 == 0.93
    assert round(s.recall, 2) == 0.77
    assert round(s.f1, 2) == 0.84


def test_scores_add_and_empty_cases() -> None:
    total = Scores.from_counts(1, 1, 0) + Scores.from_counts(2, 0, 2)
    assert (total.tp, total.fp, total.fn) == (3, 1, 2)
    nothing = Scores.from_counts(0, 0, 0)
    assert nothing.precision == 1.0 and nothing.recall == 1.0
    assert Scores.from_counts(0, 3, 4).f1 == 0.0


def test_exact_detections_all_match() -> None:
    truth = truth_of((0.0, 0.0, 0.01), (0.2, 0.0, 0.01), (0.4, 0.05, 0.01))
    ev = match_stalks([stalk_at(0.4, 0.05), stalk_at(0.0, 0.0), stalk_at(0.2, 0.0)], truth)
    assert (ev.scores.tp, ev.scores.fp, ev.scores.fn) == (3, 0, 0)
    assert sorted((m.detection, m.truth_id) for m in ev.matches) == [(0, 2), (1, 0), (2, 1)]


def test_offset_tolerance_is_3_cm_horizontal() -> None:
    truth = truth_of((0.0, 0.0, 0.01))
    assert match_stalks([stalk_at(0.029, 0.0)], truth).scores.tp == 1
    assert match_stalks([stalk_at(0.031, 0.0)], truth).scores.tp == 0
    # A detection that is short or sits higher up on the same axis still matches: the axis lines
    # are compared, not the segments' end points.
    assert match_stalks([stalk_at(0.01, 0.0, z0=0.4, z1=0.6)], truth).scores.tp == 1


def _leaning(angle: float) -> Stalk:
    """A stalk leaning ``angle`` about the window's middle, so its horizontal offsets stay
    small at both matching heights."""
    t = math.tan(angle)
    return Stalk(base=(-0.5 * t, 0.0, 0.0), top=(0.5 * t, 0.0, 1.0))


def test_angle_tolerance_is_0_15_rad() -> None:
    truth = truth_of((0.0, 0.0, 0.01))
    assert match_stalks([_leaning(0.05)], truth, MatchParams(max_offset_m=1.0)).scores.tp == 1
    assert match_stalks([_leaning(0.14)], truth, MatchParams(max_offset_m=1.0)).scores.tp == 1
    assert match_stalks([_leaning(0.16)], truth, MatchParams(max_offset_m=1.0)).scores.tp == 0


def test_leaning_axis_matched_at_two_heights() -> None:
    # Same base as the truth but leaning 0.1 rad: within angle, yet 7.5 cm off at 75 % height.
    truth = truth_of((0.0, 0.0, 0.01))
    ev = match_stalks([stalk_at(0.0, 0.0, lean_x=math.tan(0.1))], truth)
    assert ev.scores.tp == 0 and ev.scores.fp == 1 and ev.scores.fn == 1


def test_one_to_one_greedy_nearest_first() -> None:
    truth = truth_of((0.0, 0.0, 0.01), (0.04, 0.0, 0.01))
    # Detection 0 is between both, nearer truth 1; detection 1 sits exactly on truth 1.
    ev = match_stalks([stalk_at(0.025, 0.0), stalk_at(0.04, 0.0)], truth)
    pairs = {(m.detection, m.truth_id) for m in ev.matches}
    assert (1, 1) in pairs  # the exact pair is taken first
    assert (0, 0) in pairs  # detection 0 then falls to truth 0, still within 3 cm
    assert ev.scores.tp == 2

    # Two detections on one stalk: one true positive, one false positive.
    dup = match_stalks([stalk_at(0.0, 0.0), stalk_at(0.005, 0.0)], truth_of((0.0, 0.0, 0.01)))
    assert (dup.scores.tp, dup.scores.fp, dup.scores.fn) == (1, 1, 0)
    assert dup.false_positives == [1]


def test_optional_truth_is_neither_hit_nor_miss() -> None:
    truth = truth_of((0.0, 0.0, 0.01), (0.3, 0.0, 0.01))
    truth.stalks[1].visible_points = 3  # barely seen: optional
    found_optional = match_stalks([stalk_at(0.0, 0.0), stalk_at(0.3, 0.0)], truth)
    assert (found_optional.scores.tp, found_optional.scores.fp, found_optional.scores.fn) == (
        1,
        0,
        0,
    )
    assert [m.optional for m in found_optional.matches if m.truth_id == 1] == [True]
    missed_optional = match_stalks([stalk_at(0.0, 0.0)], truth)
    assert missed_optional.scores.fn == 0 and missed_optional.missed_truth_ids == []


def test_no_detections_or_no_truth() -> None:
    truth = truth_of((0.0, 0.0, 0.01), (0.3, 0.0, 0.01))
    none = match_stalks([], truth)
    assert (none.scores.tp, none.scores.fp, none.scores.fn) == (0, 0, 2)
    empty_truth = match_stalks([stalk_at(0.0, 0.0)], Truth())
    assert (empty_truth.scores.tp, empty_truth.scores.fp, empty_truth.scores.fn) == (0, 1, 0)


def test_horizontal_detection_never_matches() -> None:
    truth = truth_of((0.0, 0.0, 0.01))
    lying = Stalk(base=(-0.5, 0.0, 0.5), top=(0.5, 0.0, 0.5))
    assert match_stalks([lying], truth).scores.tp == 0


def test_matching_in_a_rotated_frame() -> None:
    """Truth moved into a camera-like frame (y down) matches detections given in that frame."""
    truth = truth_of((0.0, 0.5, 0.01), (0.2, 0.5, 0.012))
    t = np.array([[1, 0, 0, 0.1], [0, 0, -1, 0.7], [0, 1, 0, -0.5], [0, 0, 0, 1]], float)
    cam = truth.transformed(t, frame="camera")
    assert np.allclose(cam.up, [0, 0, 1] @ t[:3, :3].T)
    dets = [Stalk(base=s.base, top=s.top) for s in cam.stalks]
    assert match_stalks(dets, cam).scores.tp == 2
    # The scene window moves with the frame: heights are measured from the new origin.
    h = np.asarray(cam.up) @ np.asarray(cam.stalks[0].base)
    assert cam.window_m is not None and cam.window_m[0] == pytest.approx(h)
    # A detection leaning 0.1 rad about the window's middle matches in both frames alike.
    lean = np.tan(0.1)
    world_det = [Stalk(base=(-0.5 * lean, 0.5, 0.0), top=(0.5 * lean, 0.5, 1.0))]
    cam_det = [
        Stalk(base=tuple(t[:3, :3] @ np.asarray(d.base) + t[:3, 3]),  # type: ignore[arg-type]
              top=tuple(t[:3, :3] @ np.asarray(d.top) + t[:3, 3]))  # type: ignore[arg-type]
        for d in world_det
    ]  # fmt: skip
    assert match_stalks(world_det, truth).scores.tp == match_stalks(cam_det, cam).scores.tp == 1


def test_grasp_points() -> None:
    truth = truth_of((0.0, 0.0, 0.01), (0.3, 0.0, 0.01), (0.6, 0.0, 0.01))
    points = [
        GraspPoint(position=(0.02, 0.0, 0.5)),  # 20 mm from axis 0: within 10 + 15 mm
        GraspPoint(position=(0.0, 0.024, 0.3)),  # 24 mm: within
        GraspPoint(position=(0.3, 0.03, 0.5)),  # 30 mm from axis 1: wrong
        GraspPoint(position=(0.15, 0.0, 0.5)),  # between stalks: wrong
        GraspPoint(position=(0.6, 0.0, 1.02)),  # 2 cm above the top of stalk 2: within
    ]
    ev = score_grasp_points(points, truth)
    assert ev.correct == 3 and ev.wrong == 2
    assert ev.precision == pytest.approx(0.6)
    assert ev.per_point_truth_ids == [0, 0, None, None, 2]
    assert ev.covered_truth_ids == [0, 2]
    assert ev.coverage == pytest.approx(2 / 3)
    assert score_grasp_points([], truth).coverage == 0.0


def test_distance_to_segments() -> None:
    d = distance_to_segments([[0, 0, 2], [1, 0, 0.5]], [[0, 0, 0]], [[0, 0, 1]])
    assert np.allclose(d[:, 0], [1.0, 1.0])


def test_truth_and_result_files(tmp_path: Path) -> None:
    truth = truth_of((0.0, 0.0, 0.01))
    back = Truth.read(truth.write(tmp_path / "truth.json"))
    assert back == truth
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputFileError, match="not valid JSON"):
        Truth.read(tmp_path / "bad.json")
    (tmp_path / "wrong.json").write_text('{"stalks": [{"id": 1}]}')
    with pytest.raises(InputFileError, match=r"not a truth file: stalks\.0\.base"):
        Truth.read(tmp_path / "wrong.json")
    (tmp_path / "future.json").write_text('{"format_version": 99}')
    with pytest.raises(InputFileError, match="newer"):
        Truth.read(tmp_path / "future.json")

    result = DetectionResult(pipeline="stalks", stalks=[stalk_at(0, 0)], timings_s={"load": 0.1})
    assert DetectionResult.read(result.write(tmp_path / "r.json")) == result
    (tmp_path / "r2.json").write_text('{"pipeline": "magic"}')
    with pytest.raises(InputFileError, match="not a detection result: pipeline"):
        DetectionResult.read(tmp_path / "r2.json")
