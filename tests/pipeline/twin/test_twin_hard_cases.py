"""The twin's hard cases (issue 16) and its variants: standing leaves, tight clumps and hidden
stalks where asked for and as asked for, each from its own stream, so the baseline variant is
the field from before they existed (its output stays pinned: test_twin_checksum.py)."""

from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import StalkbotError
from pipeline.twin import (
    VARIANTS,
    FieldParams,
    TwinParams,
    generate_dataset,
    labels,
    regrow_field,
    stalk_id_from_label,
    variant_params,
)
from pipeline.twin.cameras import PROFILES
from pipeline.twin.dataset import TwinDataset
from pipeline.twin.field import generate_field
from pipeline.twin.generate import recorded_params
from pipeline.twin.params import HARD_CASES
from pipeline.twin.request import TwinRequest
from pipeline.twin.specs import FieldGeometry, StalkSpec
from pipeline.twin.variants import DEFAULT_VARIANT, VARIANT_FIELDS, variant_field

FLASH = PROFILES["flash"]
VIEW = FLASH.field_view()
TOP = FLASH.view_heights(FLASH.distance_m + 0.76 + 0.3)[1] + 0.15  # as grow_field caps it
NEW = HARD_CASES


def field(params: FieldParams, seed: int = 3, length: float = 3.0) -> FieldGeometry:
    rng = np.random.default_rng(seed)
    return generate_field(params, rng, (0.0, length), FLASH.distance_m, TOP, VIEW)


def only(**values: float) -> FieldParams:
    return variant_field("baseline").model_copy(update=values)


def stalk_key(s: StalkSpec) -> tuple:
    return (s.plant, s.row, *s.base, *s.axis, s.height_m, s.radius_base_m, *s.nodes_m)


def axis_at(s: StalkSpec, z: float) -> tuple[np.ndarray, float]:
    t = (z - s.base[2]) / s.axis[2]
    return s.base + t * s.axis, t


def surface_gap(p: np.ndarray, s: StalkSpec) -> float:
    """Horizontal distance from ``p`` to ``s``'s surface at ``p``'s height."""
    c, t = axis_at(s, float(p[2]))
    return float(np.linalg.norm(p[:2] - c[:2]) - s.radius_at(t))


def same_leaves(a: list, b: list) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(x.centers, y.centers) and np.array_equal(x.widths, y.widths)
        for x, y in zip(a, b, strict=True)
    )


# -- variants and the baseline ---------------------------------------------------------------


def test_variants_and_the_default_mix() -> None:
    assert list(VARIANTS) == ["baseline", "leaves", "clumps", "stretches", "mixed"]
    assert set(VARIANT_FIELDS) == set(VARIANTS)
    assert variant_params("mixed") == TwinParams()  # the default mix is FieldParams' defaults
    assert TwinRequest().variant == DEFAULT_VARIANT == "mixed"
    with pytest.raises(ValueError, match="unknown variant 'dense'"):
        TwinRequest(variant="dense")
    d = FieldParams()
    assert (d.standing_leaf_probability, d.clump_probability, d.hidden_stalk_probability) == (
        0.15,
        pytest.approx(1 / 3),
        0.05,
    )
    rates = {name: [getattr(variant_field(name), k) for k in NEW] for name in VARIANTS}
    assert rates["baseline"] == [0, 0, 0]
    assert rates["leaves"][0] > 0.3 and rates["leaves"][1:] == [0, 0]
    assert rates["clumps"] == [0, pytest.approx(1 / 3), 0]
    assert rates["stretches"][:2] == [0, 0]
    assert rates["stretches"][2] > 2 * d.hidden_stalk_probability
    p = variant_params("stretches")
    assert TwinParams.model_validate_json(p.model_dump_json()) == p
    with pytest.raises(StalkbotError, match=r"unknown variant 'dense'.*baseline, leaves"):
        variant_params("dense")
    with pytest.raises(ValueError, match="clump_gap_min_m"):
        FieldParams(clump_gap_min_m=0.05, clump_gap_max_m=0.03)


def test_a_dataset_from_before_the_hard_cases_regrows_without_them() -> None:
    raw = TwinParams().model_dump(mode="json")
    for key in HARD_CASES:
        del raw["field"][key]
    old = recorded_params({"params": raw})
    assert old.field == variant_field("baseline")
    new = variant_params("leaves")
    assert recorded_params({"params": new.model_dump(mode="json")}) == new


def test_baseline_is_the_field_without_hard_cases_and_they_move_nothing() -> None:
    baseline = field(variant_field("baseline"))
    zero = field(FieldParams(**dict.fromkeys(NEW, 0.0)))
    assert [stalk_key(s) for s in zero.stalks] == [stalk_key(s) for s in baseline.stalks]
    assert same_leaves(zero.leaves, baseline.leaves)
    assert not baseline.clumps and not baseline.hidden_m
    # Standing leaves and hiding blades only add leaves: every stalk and earlier leaf stays.
    added = field(only(standing_leaf_probability=0.5, hidden_stalk_probability=0.3))
    assert [stalk_key(s) for s in added.stalks] == [stalk_key(s) for s in baseline.stalks]
    assert same_leaves(added.leaves[: len(baseline.leaves)], baseline.leaves)
    assert len(added.leaves) > len(baseline.leaves) + 20 and added.hidden_m
    # A clump replaces its plant; every other plant keeps its stalks, and the plants their
    # places along the row.
    clumped = field(only(clump_probability=1 / 3))
    in_clumps = {clumped.stalks[c.stalks[0]].plant for c in clumped.clumps}
    assert 0.2 < len(in_clumps) / (clumped.stalks[-1].plant + 1) < 0.5
    mine = {s.plant: [] for s in baseline.stalks}
    for s in baseline.stalks:
        mine[s.plant].append(stalk_key(s))
    theirs = {s.plant: [] for s in clumped.stalks}
    for s in clumped.stalks:
        theirs[s.plant].append(stalk_key(s))
    assert theirs.keys() == mine.keys()
    assert all(theirs[p] == mine[p] for p in mine if p not in in_clumps)
    assert [s.id for s in clumped.stalks] == list(range(len(clumped.stalks)))


# -- each hard case's geometry ---------------------------------------------------------------


def test_standing_leaves_stand_near_vertical_a_few_cm_from_a_stalk() -> None:
    params = variant_field("leaves")
    baseline = field(variant_field("baseline"), seed=5)
    f = field(params, seed=5)
    standing = f.leaves[len(baseline.leaves) :]  # standing leaves come after the others
    plants = baseline.stalks[-1].plant + 1
    assert 0.35 * plants < len(standing) <= plants
    tops = []
    for leaf in standing:
        assert leaf.label == labels.LEAF
        assert 0.0199 <= leaf.widths.max() <= 0.05 + 1e-9
        first = leaf.centers[1] - leaf.centers[0]
        elevation = np.arctan2(first[2], np.linalg.norm(first[:2]))
        assert np.pi / 2 - 0.3 - 1e-9 <= elevation <= np.pi / 2 - 0.02 + 1e-9
        rise = leaf.centers[-1, 2] - leaf.centers[0, 2]
        length = np.linalg.norm(np.diff(leaf.centers, axis=0), axis=1).sum()
        assert 0.2 - 1e-6 <= length <= 0.5 + 1e-6 and rise > 0.8 * length  # stays standing
        foot = leaf.centers[0]
        nearest = min(surface_gap(foot, s) for s in f.stalks if abs(s.base[0] - foot[0]) < 1.0)
        assert 0.02 - 1e-9 <= nearest <= 0.05 + 1e-9
        tops.append(foot[2] - f.ground.height(foot[0], foot[1]))
    # At any height, from near the ground up to the top of the view.
    assert min(tops) < 0.2 and max(tops) > 0.6
    # About half are as pale as a stalk (red/green like a stalk's 0.86), the rest leaf green.
    red_green = np.array([leaf.tint[0] / leaf.tint[1] for leaf in standing])
    assert 0.25 < (red_green > 0.8).mean() < 0.75 and (red_green < 0.7).mean() > 0.25


def test_clumps_are_near_parallel_stalks_2_to_4_cm_apart() -> None:
    params = variant_field("clumps")
    f = field(params, seed=7)
    by_id = {s.id: s for s in f.stalks}
    assert len(f.clumps) > 5
    sizes = {len(c.stalks) for c in f.clumps}
    assert sizes == {2, 3}
    for c in f.clumps:
        members = [by_id[i] for i in c.stalks]
        assert len({s.plant for s in members}) == 1
        assert sum(s.plant == members[0].plant for s in f.stalks) == len(members)  # no tillers
        for s in members:
            assert np.arccos(s.axis[2]) <= params.lean_max_rad + 1e-9
        for a, b in pairwise(members):
            assert (
                np.arccos(np.clip(a.axis @ b.axis, -1, 1)) <= 2 * params.clump_splay_max_rad + 1e-9
            )
            assert 0.02 - 0.001 <= clearance(a, b, c.z_m) <= 0.04 + 0.001  # as drawn
            for z in c.z_m + np.linspace(-0.3, 0.3, 5):  # and about so over a view's height
                assert 0.02 - 0.008 <= clearance(a, b, z) <= 0.04 + 0.008
        for i, a in enumerate(members):  # and no two closer than neighbours
            for b in members[i + 1 :]:
                assert clearance(a, b, c.z_m) >= 0.02 - 0.001


def clearance(a: StalkSpec, b: StalkSpec, z: float) -> float:
    """The gap between the surfaces of near-parallel stalks ``a`` and ``b`` at height ``z``."""
    p, t_a = axis_at(a, z)
    t_b = float((p - b.base) @ b.axis)
    d = np.linalg.norm(np.cross(p - b.base, b.axis))
    return float(d - a.radius_at(t_a) - b.radius_at(t_b))


def test_hiding_blades_cross_in_front_outside_the_robot_band() -> None:
    params = variant_field("stretches")
    baseline = field(variant_field("baseline"), seed=2)
    f = field(params, seed=2)
    hiding = f.leaves[len(baseline.leaves) :]
    assert f.hidden_m and len(hiding) >= 4 * len(f.hidden_m)
    by_id = {s.id: s for s in f.stalks}
    for sid, (w0, w1) in f.hidden_m.items():
        s = by_id[sid]
        assert s.row == 0 and 0.10 - 1e-9 <= w1 - w0 <= 0.25 + 1e-9
        lo, hi = FLASH.view_heights(s.base[1])
        ground = f.ground.height(s.base[0], 0.0)
        assert lo + ground - 0.05 <= w0 and w1 <= hi + ground + 0.05  # inside the view
    for leaf in hiding:
        assert leaf.label == labels.LEAF and leaf.widths.max() <= 0.08 + 1e-9
        assert (leaf.centers[:, 1] > params.robot_clearance_m).all()
    # Each hidden stalk has blades crossing a few centimetres to about ten in front of it.
    for sid in f.hidden_m:
        s = by_id[sid]
        fronts = []
        for leaf in hiding:
            c, t = axis_at(s, float(np.median(leaf.centers[:, 2])))
            at = np.argmin(np.abs(leaf.centers[:, 0] - c[0]))
            if abs(leaf.centers[at, 0] - c[0]) < 0.02:  # it crosses the stalk's line of sight
                fronts.append(c[1] - s.radius_at(t) - leaf.centers[at, 1])
        fronts = np.array(fronts)
        assert ((fronts > 0.02) & (fronts < 0.12)).sum() >= 3, (sid, fronts)


def seen_heights(ds: TwinDataset) -> dict[int, np.ndarray]:
    """World heights of each stalk's points in the dataset's truth clouds, by the labels."""
    seen: dict[int, list[np.ndarray]] = {}
    for frame in ds.frames:
        world = frame.cloud().transformed(frame.pose).xyz
        sid = stalk_id_from_label(frame.labels())
        for i in np.unique(sid[sid >= 0]):
            seen.setdefault(int(i), []).append(world[sid == i, 2])
    return {i: np.concatenate(v) for i, v in seen.items()}


@pytest.mark.slow
def test_a_hidden_stalk_is_seen_only_in_its_window(tmp_path: Path) -> None:
    def flash(variant: str) -> TwinDataset:
        return generate_dataset(tmp_path / variant, "flash", 3, frames=2, scale=0.2,
                                stereo=False, params=variant_params(variant))  # fmt: skip

    ds, baseline = flash("stretches"), flash("baseline")
    f = regrow_field(ds)
    assert f.hidden_m
    z, z_before = seen_heights(ds), seen_heights(baseline)
    truth = {s.id: s for s in ds.truth.stalks}
    visible = narrowed = 0
    for sid, (w0, w1) in f.hidden_m.items():
        assert truth[sid].visible_points == len(z.get(sid, ()))
        if sid not in z:
            continue
        visible += len(z[sid]) >= 20
        assert np.ptp(z[sid]) <= 0.25 + 0.02
        assert w0 - 0.02 <= z[sid].min() and z[sid].max() <= w1 + 0.02
        # The same stalk without the hiding blades (the baseline's stalks are the same).
        narrowed += np.ptp(z_before.get(sid, [0.0])) > 0.4
    assert visible >= 1 and narrowed >= 1
