"""The study's statistics on paired data (paper: "Evaluation Criteria"; SPEC erratum 8).

All tests come from :mod:`scipy.stats`; the tests cross-check them against statsmodels.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import scipy.stats as ss

__all__ = ["descriptives", "paired_one_tailed", "tost_paired", "effect_size_dz",
           "power_one_sided", "n_for_power", "normality", "wilcoxon_one_tailed"]


def _arr(x, name):
    a = np.asarray(x, dtype=float).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def descriptives(x) -> dict:
    """``{"n", "mean", "sd"}`` (sd with ddof = 1, as the paper's tables)."""
    a = _arr(x, "x")
    return {"n": int(a.size), "mean": float(a.mean()) if a.size else float("nan"),
            "sd": float(a.std(ddof=1)) if a.size > 1 else float("nan")}


def paired_one_tailed(a, b, *, alternative: str, alpha: float) -> dict:
    """One-tailed paired t-test of ``mean(a − b)`` (``alternative`` "less" or "greater").

    H1 for RMSE: LISC better than NC means ``a = LISC, b = NC, alternative = "less"``; for
    the questionnaire (higher is better) ``alternative = "greater"``.
    """
    a, b = _arr(a, "a"), _arr(b, "b")
    if a.shape != b.shape or a.size < 2:
        raise ValueError("paired test: expected two samples of the same size ≥ 2")
    if alternative not in ("less", "greater"):
        raise ValueError("alternative: expected 'less' or 'greater'")
    r = ss.ttest_rel(a, b, alternative=alternative)
    return {"t": float(r.statistic), "df": int(a.size - 1), "p": float(r.pvalue),
            "alpha": float(alpha), "accepted": bool(r.pvalue < alpha),
            "alternative": alternative, "mean_diff": float(np.mean(a - b))}


def tost_paired(x1, x2, low: float, upp: float, *, alpha: float) -> dict:
    """Paired two one-sided tests of ``d = x1 − x2`` against the bounds ``(low, upp)``.

    ``p_lower`` tests H0: mean(d) ≤ low; ``p_upper`` tests H0: mean(d) ≥ upp. Equivalence is
    declared only when **both** are below α, i.e. when the (1 − 2α) CI lies inside the
    bounds (SPEC erratum 8: the paper's reading of p = [0.15, 0.43] is wrong).
    """
    x1, x2 = _arr(x1, "x1"), _arr(x2, "x2")
    if x1.shape != x2.shape or x1.size < 2:
        raise ValueError("TOST: expected two samples of the same size ≥ 2")
    if not low < upp:
        raise ValueError(f"TOST bounds: expected low < upp, got {low}, {upp}")
    d = x1 - x2
    n = d.size
    lo = ss.ttest_1samp(d, low, alternative="greater")
    hi = ss.ttest_1samp(d, upp, alternative="less")
    se = d.std(ddof=1) / math.sqrt(n)
    tq = ss.t.ppf(1 - alpha, n - 1)
    ci = (float(d.mean() - tq * se), float(d.mean() + tq * se))
    p_lower, p_upper = float(lo.pvalue), float(hi.pvalue)
    return {"low": float(low), "upp": float(upp), "mean_diff": float(d.mean()),
            "t_lower": float(lo.statistic), "t_upper": float(hi.statistic), "df": int(n - 1),
            "p_lower": p_lower, "p_upper": p_upper, "p": max(p_lower, p_upper),
            "ci90" if abs(alpha - 0.05) < 1e-12 else f"ci{round(100 * (1 - 2 * alpha))}": list(ci),
            "ci_level": 1 - 2 * alpha, "alpha": float(alpha),
            "equivalent": bool(p_lower < alpha and p_upper < alpha)}


def effect_size_dz(d, *, level: float = 0.95) -> dict:
    """Cohen's d_z = mean(d)/sd(d) with an exact CI by inverting the noncentral t.

    The CI is ``[δ_lo, δ_hi]/√n`` where ``nct.cdf(t_obs; n−1, δ)`` equals (1 ± level)/2.
    """
    d = _arr(d, "d")
    n = d.size
    if n < 3:
        raise ValueError("effect size: expected at least 3 pairs")
    sd = d.std(ddof=1)
    dz = float(d.mean() / sd) if sd > 0 else float("inf") * np.sign(d.mean())
    if not math.isfinite(dz):
        return {"dz": dz, "ci": [dz, dz], "level": level}
    t_obs = dz * math.sqrt(n)
    df = n - 1

    # The noncentrality's standard error is about sqrt(1 + t²/(2 df)): bracket by it.
    spread = 8.0 * math.sqrt(1.0 + t_obs * t_obs / (2.0 * df))

    def solve(target):
        f = lambda nc: ss.nct.cdf(t_obs, df, nc) - target  # noqa: E731
        return scipy.optimize.brentq(f, t_obs - spread, t_obs + spread, xtol=1e-12)

    a = (1 - level) / 2
    try:
        ci = [solve(1 - a) / math.sqrt(n), solve(a) / math.sqrt(n)]
        method = "noncentral t"
    except (ValueError, RuntimeError):
        # nct.cdf is NaN far in the tail (huge t): the normal approximation instead.
        z = ss.norm.ppf(1 - a)
        se = math.sqrt(1.0 / n + dz * dz / (2.0 * n))
        ci = [dz - z * se, dz + z * se]
        method = "normal approximation"
    return {"dz": dz, "ci": ci, "level": level, "ci_method": method}


def power_one_sided(dz: float, n: int, alpha: float) -> float:
    """Power of the one-tailed paired t-test at effect d_z (in the tested direction)."""
    if n < 2:
        return float("nan")
    df = n - 1
    tc = ss.t.ppf(1 - alpha, df)
    return float(ss.nct.sf(tc, df, dz * math.sqrt(n)))


def n_for_power(dz: float, alpha: float, power: float = 0.8, n_max: int = 100000) -> int | None:
    """Smallest n with :func:`power_one_sided` ≥ power (None when d_z ≤ 0 or n > n_max)."""
    if not (dz > 0) or not math.isfinite(dz):
        return None
    lo, hi = 2, 4
    while power_one_sided(dz, hi, alpha) < power:
        lo, hi = hi, hi * 2
        if hi > n_max:
            return None
    while lo < hi:
        mid = (lo + hi) // 2
        if power_one_sided(dz, mid, alpha) >= power:
            hi = mid
        else:
            lo = mid + 1
    return int(lo)


def normality(d) -> dict:
    """Shapiro–Wilk on the paired differences."""
    d = _arr(d, "d")
    if d.size < 3:
        return {"W": float("nan"), "p": float("nan"), "n": int(d.size)}
    if np.ptp(d) == 0:
        return {"W": 1.0, "p": 1.0, "n": int(d.size)}
    r = ss.shapiro(d)
    return {"W": float(r.statistic), "p": float(r.pvalue), "n": int(d.size)}


def wilcoxon_one_tailed(a, b, *, alternative: str) -> dict:
    """Wilcoxon signed-rank test of a − b (robustness check of the t-test)."""
    a, b = _arr(a, "a"), _arr(b, "b")
    d = a - b
    if np.all(d == 0):
        return {"W": float("nan"), "p": 1.0}
    r = ss.wilcoxon(a, b, alternative=alternative)
    return {"W": float(r.statistic), "p": float(r.pvalue)}
