"""Equivalence of automated and manual penetrometer readings: the two one-sided tests (TOST)
of thesis Appendix E.

Both tests compare differences from ground truth (each stalk's mean manual reading). Null 1:
the automated mean is lower by more than the margin; null 2: higher by more than the margin.
Equivalence is concluded when both are rejected. Appendix E uses a z-test on summary statistics
with the two-sided 99 % critical value z_0.995 = 2.58 and a margin of 15 % of the mean reading;
:func:`tost_welch` is the same test on raw readings with Welch's t. Forces are newtons.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, Field
from scipy import stats

from pipeline.errors import StalkbotError

LBF_N = 4.4482216152605
"""One pound-force in newtons (the thesis reports lbf)."""


class TostParams(BaseModel):
    """Appendix E: 99 % confidence, margin +-15 % of the mean reading."""

    confidence: float = Field(default=0.99, gt=0.5, lt=1.0)
    margin_fraction: float = Field(default=0.15, gt=0.0, lt=1.0)

    @property
    def critical_z(self) -> float:
        """z_{(1 + confidence) / 2}, e.g. z_0.995 = 2.58 at 99 % as in Appendix E."""
        return float(stats.norm.ppf(0.5 + self.confidence / 2.0))


class TostResult(BaseModel):
    """Statistics of both one-sided tests: ``stat_lower`` tests null 1 (reject if > critical),
    ``stat_upper`` null 2 (reject if < -critical)."""

    mean_difference_n: float
    standard_error_n: float
    margin_n: float
    stat_lower: float
    stat_upper: float
    critical: float
    df: float | None = None
    reject_lower: bool
    reject_upper: bool

    @property
    def equivalent(self) -> bool:
        return self.reject_lower and self.reject_upper


def _result(d: float, se: float, margin: float, crit: float, df: float | None) -> TostResult:
    if not (se > 0 and math.isfinite(se)):
        raise StalkbotError("TOST needs a positive, finite standard error (spread in the data)")
    lo, hi = (d + margin) / se, (d - margin) / se
    return TostResult(
        mean_difference_n=d, standard_error_n=se, margin_n=margin, stat_lower=lo, stat_upper=hi,
        critical=crit, df=df, reject_lower=lo > crit, reject_upper=hi < -crit,
    )  # fmt: skip


def tost_z(
    mean_a_n: float,
    sd_a_n: float,
    n_a: int,
    mean_b_n: float,
    sd_b_n: float,
    n_b: int,
    margin_n: float,
    params: TostParams | None = None,
) -> TostResult:
    """Appendix E's z-test on summary statistics: difference of means a - b against
    +-``margin_n``, standard error sqrt(sd_a^2 / n_a + sd_b^2 / n_b)."""
    p = params or TostParams()
    if min(n_a, n_b) < 2 or margin_n <= 0:
        raise StalkbotError("TOST needs at least 2 readings per group and a positive margin")
    se = math.sqrt(sd_a_n**2 / n_a + sd_b_n**2 / n_b)
    return _result(mean_a_n - mean_b_n, se, margin_n, p.critical_z, None)


def tost_welch(
    a_n: Sequence[float] | np.ndarray,
    b_n: Sequence[float] | np.ndarray,
    margin_n: float,
    params: TostParams | None = None,
) -> TostResult:
    """TOST on raw readings (or differences from truth) with Welch's t and its
    Welch-Satterthwaite degrees of freedom."""
    p = params or TostParams()
    a, b = np.asarray(a_n, dtype=np.float64), np.asarray(b_n, dtype=np.float64)
    if a.size < 2 or b.size < 2 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise StalkbotError("TOST needs at least 2 finite readings per group")
    if margin_n <= 0:
        raise StalkbotError("TOST margin must be positive")
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1)) if se > 0 else math.nan
    crit = float(stats.t.ppf(0.5 + p.confidence / 2.0, df))
    return _result(float(a.mean() - b.mean()), se, margin_n, crit, float(df))


def compare_readings(
    automated_n: Sequence[float],
    manual_n: Sequence[Sequence[float]],
    params: TostParams | None = None,
) -> TostResult:
    """Appendix E's procedure on per-stalk data: ``automated_n[i]`` and the manual readings
    ``manual_n[i]`` of stalk i. Ground truth is each stalk's manual mean; the margin is
    ``margin_fraction`` of the mean of all manual readings; Welch TOST on the differences."""
    p = params or TostParams()
    if len(automated_n) != len(manual_n) or not automated_n:
        raise StalkbotError("need one automated reading and a list of manual ones per stalk")
    truth = np.array([np.mean(m) for m in manual_n])
    auto_diff = np.asarray(automated_n, dtype=np.float64) - truth
    manual_diff = np.concatenate(
        [np.asarray(m, dtype=np.float64) - t for m, t in zip(manual_n, truth, strict=True)]
    )
    margin = p.margin_fraction * float(np.mean(np.concatenate([np.asarray(m) for m in manual_n])))
    return tost_welch(auto_diff, manual_diff, margin, p)
