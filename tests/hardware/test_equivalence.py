"""TOST of Appendix E on the thesis's own numbers, and the Welch variant."""

import numpy as np
import pytest

from hardware.equivalence import LBF_N, TostParams, compare_readings, tost_welch, tost_z
from pipeline.errors import StalkbotError


def test_thesis_numbers_reject_both_nulls() -> None:
    # Appendix E: manual n 258, SD 2.32 lbf; automated n 46, mean diff 0.52 lbf, SD 2.30 lbf;
    # the margin is the default 15 % of the 17.15 lbf mean reading (2.57 lbf).
    margin_n = TostParams().margin_fraction * 17.15 * LBF_N
    r = tost_z(0.52 * LBF_N, 2.30 * LBF_N, 46, 0.0, 2.32 * LBF_N, 258, margin_n)
    assert r.margin_n / LBF_N == pytest.approx(2.57, abs=0.005)
    assert r.standard_error_n / LBF_N == pytest.approx(0.3684, abs=0.001)
    assert r.stat_lower == pytest.approx(8.39, abs=0.02)
    assert r.stat_upper == pytest.approx(-5.57, abs=0.02)
    assert r.critical == pytest.approx(2.58, abs=0.005)
    assert r.reject_lower and r.reject_upper and r.equivalent


def test_non_equivalent_when_the_margin_is_too_tight() -> None:
    r = tost_z(0.52 * LBF_N, 2.30 * LBF_N, 46, 0.0, 2.32 * LBF_N, 258, 1.0 * LBF_N)
    assert r.reject_lower and not r.reject_upper and not r.equivalent


def test_welch_matches_z_for_large_samples_and_detects_bias() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(0.5, 2.3, 4000)
    b = rng.normal(0.0, 2.3, 4000)
    w = tost_welch(a, b, 2.57)
    z = tost_z(a.mean(), a.std(ddof=1), a.size, b.mean(), b.std(ddof=1), b.size, 2.57)
    assert w.stat_lower == pytest.approx(z.stat_lower, rel=1e-9)
    assert w.critical == pytest.approx(z.critical, abs=0.01) and w.df > 1000
    assert w.equivalent
    biased = tost_welch(a + 3.0, b, 2.57)
    assert not biased.equivalent


def test_compare_readings_builds_truth_from_manual_means() -> None:
    rng = np.random.default_rng(1)
    strength = rng.normal(76.0, 10.0, 46)
    manual = [s * (1 + 0.135 * rng.standard_normal(6)) for s in strength]
    auto = strength * (1 + 0.13 * rng.standard_normal(46))
    r = compare_readings(list(auto), manual, TostParams(margin_fraction=0.15))
    assert r.margin_n == pytest.approx(0.15 * np.mean(np.concatenate(manual)))
    assert r.equivalent


def test_bad_inputs() -> None:
    with pytest.raises(StalkbotError):
        tost_welch([1.0], [1.0, 2.0], 1.0)
    with pytest.raises(StalkbotError):
        tost_welch([1.0, np.nan], [1.0, 2.0], 1.0)
    with pytest.raises(StalkbotError):
        tost_z(0, 1, 10, 0, 1, 10, 0.0)
    with pytest.raises(StalkbotError):
        compare_readings([1.0], [[1.0], [2.0]])
