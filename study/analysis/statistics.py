"""The study's statistics on paired data (paper: "Evaluation Criteria"; SPEC erratum 8).

All tests come from :mod:`scipy.stats`; the tests cross-check them against statsmodels.
Results are frozen types with one ``to_dict()`` each (the JSON of ``lisc analyze``):
callers read attributes, never guessed keys.

Levels: a one-tailed test at α reports its mean difference and d_z with a one-sided
(1 − α) interval (the side the alternative points to); a TOST at α reports the two-sided
(1 − 2α) interval, which lies inside the bounds exactly when both one-sided p are below α.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.integrate
import scipy.optimize
import scipy.stats as ss

__all__ = ["Interval", "EffectSize", "Normality", "Wilcoxon", "PairedTest", "TOST",
           "descriptives", "paired_one_tailed", "tost_paired", "effect_size_dz",
           "power_one_sided", "n_for_power", "tost_power", "n_for_tost", "normality",
           "wilcoxon_one_tailed", "adjust"]


def _num(x):
    """A float for JSON: NaN and ±inf become None (standard JSON has neither)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclasses.dataclass(frozen=True)
class Interval:
    """A confidence interval ``[lo, hi]`` at ``level``; one-sided ones have an infinite end
    (``sided`` "lower": [lo, ∞), "upper": (−∞, hi], "two")."""

    lo: float
    hi: float
    level: float
    sided: str = "two"

    def to_dict(self) -> dict:
        return {"lo": _num(self.lo), "hi": _num(self.hi), "level": self.level,
                "sided": self.sided}


@dataclasses.dataclass(frozen=True)
class EffectSize:
    """Cohen's d_z = mean(d)/sd(d) with its interval."""

    dz: float
    ci: Interval
    method: str

    def to_dict(self) -> dict:
        return {"dz": _num(self.dz), "ci": self.ci.to_dict(), "method": self.method}


@dataclasses.dataclass(frozen=True)
class Normality:
    """Shapiro–Wilk on the paired differences."""

    W: float
    p: float
    n: int

    def to_dict(self) -> dict:
        return {"W": _num(self.W), "p": _num(self.p), "n": self.n}


@dataclasses.dataclass(frozen=True)
class Wilcoxon:
    """Wilcoxon signed-rank test beside a t-test (same direction)."""

    W: float
    p: float
    alternative: str

    def to_dict(self) -> dict:
        return {"W": _num(self.W), "p": _num(self.p), "alternative": self.alternative}


@dataclasses.dataclass(frozen=True)
class PairedTest:
    """A one-tailed paired t-test of mean(a − b) (H1), decided at ``alpha``.

    ``alpha`` is the level the raw ``p`` is compared with (the family's α after its
    correction); ``p_adjusted`` is compared with ``family_alpha``; both give one decision.
    """

    outcome: str
    unit: str
    n: int
    t: float
    df: int
    p: float
    alternative: str
    mean_diff: float
    ci: Interval                      # of mean(a − b), one-sided at 1 − alpha
    alpha: float
    effect: EffectSize | None = None  # d_z in the tested direction, one-sided at 1 − alpha
    shapiro: Normality | None = None
    wilcoxon: Wilcoxon | None = None
    family: str | None = None
    family_alpha: float | None = None
    correction: str = "none"
    p_adjusted: float | None = None

    @property
    def supported(self) -> bool:
        p = self.p if self.p_adjusted is None else self.p_adjusted
        a = self.alpha if self.family_alpha is None else self.family_alpha
        return bool(p < a)

    @property
    def decision(self) -> str:
        return "supported" if self.supported else "not supported"

    def to_dict(self) -> dict:
        return {"test": "one-tailed paired t-test", "outcome": self.outcome,
                "unit": self.unit, "n": self.n, "t": _num(self.t), "df": self.df,
                "p": _num(self.p), "alpha": self.alpha, "alternative": self.alternative,
                "mean_diff": _num(self.mean_diff), "ci": self.ci.to_dict(),
                "dz": None if self.effect is None else _num(self.effect.dz),
                "effect": None if self.effect is None else self.effect.to_dict(),
                "shapiro": None if self.shapiro is None else self.shapiro.to_dict(),
                "wilcoxon": None if self.wilcoxon is None else self.wilcoxon.to_dict(),
                "family": self.family, "family_alpha": self.family_alpha,
                "correction": self.correction, "p_adjusted": _num(self.p_adjusted),
                "supported": self.supported, "decision": self.decision}


@dataclasses.dataclass(frozen=True)
class TOST:
    """Paired two one-sided tests of d = x1 − x2 against ``(low, upp)`` (H2).

    Equivalence is shown only when **both** one-sided p are below ``alpha``, i.e. when the
    (1 − 2α) CI lies inside the bounds (SPEC erratum 8: the paper's reading is wrong).
    """

    outcome: str
    unit: str
    n: int
    low: float
    upp: float
    mean_diff: float
    t_lower: float
    t_upper: float
    df: int
    p_lower: float
    p_upper: float
    ci: Interval                      # two-sided at 1 − 2·alpha
    alpha: float
    effect: EffectSize | None = None  # d_z of x1 − x2 at the same level
    shapiro: Normality | None = None
    family: str | None = None
    family_alpha: float | None = None
    correction: str = "none"
    p_adjusted: float | None = None

    @property
    def p(self) -> float:
        return max(self.p_lower, self.p_upper)

    @property
    def equivalent(self) -> bool:
        p = self.p if self.p_adjusted is None else self.p_adjusted
        a = self.alpha if self.family_alpha is None else self.family_alpha
        return bool(p < a)

    @property
    def decision(self) -> str:
        return "equivalence shown" if self.equivalent else "equivalence not shown"

    def to_dict(self) -> dict:
        return {"test": "paired TOST", "outcome": self.outcome, "unit": self.unit,
                "n": self.n, "low": self.low, "upp": self.upp,
                "mean_diff": _num(self.mean_diff), "t_lower": _num(self.t_lower),
                "t_upper": _num(self.t_upper), "df": self.df, "p_lower": _num(self.p_lower),
                "p_upper": _num(self.p_upper), "p": _num(self.p), "ci": self.ci.to_dict(),
                "ci_level": self.ci.level, "alpha": self.alpha,
                "dz": None if self.effect is None else _num(self.effect.dz),
                "effect": None if self.effect is None else self.effect.to_dict(),
                "shapiro": None if self.shapiro is None else self.shapiro.to_dict(),
                "family": self.family, "family_alpha": self.family_alpha,
                "correction": self.correction, "p_adjusted": _num(self.p_adjusted),
                "equivalent": self.equivalent, "decision": self.decision}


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


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not 0 < alpha < 0.5:
        raise ValueError(f"alpha: expected 0 < alpha < 0.5, got {alpha}")
    return alpha


def paired_one_tailed(a, b, *, alternative: str, alpha: float, outcome: str = "",
                      unit: str = "") -> PairedTest:
    """One-tailed paired t-test of ``mean(a − b)`` (``alternative`` "less" or "greater").

    H1 for RMSE: LISC better than NC means ``a = LISC, b = NC, alternative = "less"``; for
    the questionnaire (higher is better) ``alternative = "greater"``. The interval of the
    mean difference is one-sided at 1 − α, on the side of the alternative; with n ≥ 3 the
    test carries d_z (positive: the tested direction), Shapiro–Wilk and Wilcoxon.
    """
    a, b = _arr(a, "a"), _arr(b, "b")
    if a.shape != b.shape or a.size < 2:
        raise ValueError("paired test: expected two samples of the same size ≥ 2")
    if alternative not in ("less", "greater"):
        raise ValueError("alternative: expected 'less' or 'greater'")
    alpha = _check_alpha(alpha)
    d = a - b
    n = d.size
    r = ss.ttest_rel(a, b, alternative=alternative)
    se = d.std(ddof=1) / math.sqrt(n)
    tq = ss.t.ppf(1 - alpha, n - 1)
    if alternative == "less":
        ci = Interval(-math.inf, float(d.mean() + tq * se), 1 - alpha, "upper")
    else:
        ci = Interval(float(d.mean() - tq * se), math.inf, 1 - alpha, "lower")
    extra = {}
    if n >= 3:
        good = -d if alternative == "less" else d
        extra = {"effect": effect_size_dz(good, level=1 - alpha, sided="lower"),
                 "shapiro": normality(d),
                 "wilcoxon": wilcoxon_one_tailed(a, b, alternative=alternative)}
    return PairedTest(outcome=outcome, unit=unit, n=int(n), t=float(r.statistic),
                      df=int(n - 1), p=float(r.pvalue), alternative=alternative,
                      mean_diff=float(d.mean()), ci=ci, alpha=alpha, **extra)


def tost_paired(x1, x2, low: float, upp: float, *, alpha: float, outcome: str = "",
                unit: str = "") -> TOST:
    """Paired two one-sided tests of ``d = x1 − x2`` against the bounds ``(low, upp)``.

    ``p_lower`` tests H0: mean(d) ≤ low; ``p_upper`` tests H0: mean(d) ≥ upp; the interval
    is the two-sided (1 − 2α) CI of mean(d), d_z's at the same level.
    """
    x1, x2 = _arr(x1, "x1"), _arr(x2, "x2")
    if x1.shape != x2.shape or x1.size < 2:
        raise ValueError("TOST: expected two samples of the same size ≥ 2")
    if not low < upp:
        raise ValueError(f"TOST bounds: expected low < upp, got {low}, {upp}")
    alpha = _check_alpha(alpha)
    d = x1 - x2
    n = d.size
    lo = ss.ttest_1samp(d, low, alternative="greater")
    hi = ss.ttest_1samp(d, upp, alternative="less")
    se = d.std(ddof=1) / math.sqrt(n)
    tq = ss.t.ppf(1 - alpha, n - 1)
    ci = Interval(float(d.mean() - tq * se), float(d.mean() + tq * se), 1 - 2 * alpha)
    extra = {}
    if n >= 3:
        extra = {"effect": effect_size_dz(d, level=1 - 2 * alpha), "shapiro": normality(d)}
    return TOST(outcome=outcome, unit=unit, n=int(n), low=float(low), upp=float(upp),
                mean_diff=float(d.mean()), t_lower=float(lo.statistic),
                t_upper=float(hi.statistic), df=int(n - 1), p_lower=float(lo.pvalue),
                p_upper=float(hi.pvalue), ci=ci, alpha=alpha, **extra)


def effect_size_dz(d, *, level: float = 0.95, sided: str = "two") -> EffectSize:
    """Cohen's d_z = mean(d)/sd(d) with an exact CI by inverting the noncentral t.

    Two-sided: ``[δ_lo, δ_hi]/√n`` where ``nct.cdf(t_obs; n−1, δ)`` equals (1 ± level)/2;
    ``sided="lower"``: the bound [δ_lo/√n, ∞) with ``nct.cdf(t_obs; n−1, δ_lo) = level``.
    """
    d = _arr(d, "d")
    n = d.size
    if n < 3:
        raise ValueError("effect size: expected at least 3 pairs")
    if sided not in ("two", "lower"):
        raise ValueError("sided: expected 'two' or 'lower'")
    sd = d.std(ddof=1)
    if sd > 0:
        dz = float(d.mean() / sd)
    else:   # identical differences: ±inf, or undefined when they are all 0
        dz = math.copysign(math.inf, d.mean()) if d.mean() != 0 else math.nan
    if not math.isfinite(dz):
        return EffectSize(dz, Interval(dz, dz, level, sided), "degenerate (sd = 0)")
    t_obs = dz * math.sqrt(n)
    df = n - 1

    # The noncentrality's standard error is about sqrt(1 + t²/(2 df)): bracket by it.
    spread = 8.0 * math.sqrt(1.0 + t_obs * t_obs / (2.0 * df))

    def solve(target):
        f = lambda nc: ss.nct.cdf(t_obs, df, nc) - target  # noqa: E731
        return scipy.optimize.brentq(f, t_obs - spread, t_obs + spread, xtol=1e-12)

    a = (1 - level) / 2 if sided == "two" else 1 - level
    try:
        lo = solve(1 - a) / math.sqrt(n)
        hi = solve(a) / math.sqrt(n) if sided == "two" else math.inf
        method = "noncentral t"
    except (ValueError, RuntimeError):
        # nct.cdf is NaN far in the tail (huge t): the normal approximation instead.
        z = ss.norm.ppf(1 - a)
        se = math.sqrt(1.0 / n + dz * dz / (2.0 * n))
        lo, hi = dz - z * se, (dz + z * se if sided == "two" else math.inf)
        method = "normal approximation"
    return EffectSize(dz, Interval(float(lo), float(hi), level, sided), method)


def power_one_sided(dz: float, n: int, alpha: float) -> float:
    """Power of the one-tailed paired t-test at effect d_z (in the tested direction), from
    the noncentral t: ``P(T > t_{1−α, n−1})`` with noncentrality ``d_z √n``."""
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


def tost_power(n: int, *, sd_diff: float, mean_diff: float, low: float, upp: float,
               alpha: float) -> float:
    """Exact power of the paired TOST with n pairs: ``P(low + c·s < d̄ < upp − c·s)``,
    c = t_{1−α, n−1}/√n, with d̄ ~ N(μ, σ²/n) independent of s ~ σ·√(χ²_{n−1}/(n−1)),
    integrated numerically over s (the bivariate noncentral t, Owen 1965)."""
    if n < 2:
        return 0.0
    df = n - 1
    c = ss.t.ppf(1 - alpha, df) / math.sqrt(n)
    sem = sd_diff / math.sqrt(n)
    s_max = (upp - low) / (2 * c)     # beyond it the acceptance interval is empty

    def integrand(s):
        a, b = low + c * s, upp - c * s
        p = ss.norm.cdf((b - mean_diff) / sem) - ss.norm.cdf((a - mean_diff) / sem)
        # density of s: s²·df/σ² ~ χ²_df
        u = s * s * df / (sd_diff * sd_diff)
        return max(p, 0.0) * ss.chi2.pdf(u, df) * 2 * s * df / (sd_diff * sd_diff)
    val, _ = scipy.integrate.quad(integrand, 0.0, s_max, limit=200, epsabs=1e-10)
    return float(min(max(val, 0.0), 1.0))


def n_for_tost(*, sd_diff: float, mean_diff: float, low: float, upp: float, alpha: float,
               power: float = 0.8, n_max: int = 100000) -> int | None:
    """Smallest n with :func:`tost_power` ≥ power (None if the true difference is not
    inside the bounds or n > n_max)."""
    if not low < mean_diff < upp or not sd_diff > 0:
        return None
    kw = dict(sd_diff=sd_diff, mean_diff=mean_diff, low=low, upp=upp, alpha=alpha)
    lo, hi = 2, 4
    while tost_power(hi, **kw) < power:
        lo, hi = hi, hi * 2
        if hi > n_max:
            return None
    while lo < hi:
        mid = (lo + hi) // 2
        if tost_power(mid, **kw) >= power:
            hi = mid
        else:
            lo = mid + 1
    return int(lo)


def normality(d) -> Normality:
    """Shapiro–Wilk on the paired differences."""
    d = _arr(d, "d")
    if d.size < 3:
        return Normality(float("nan"), float("nan"), int(d.size))
    if np.ptp(d) == 0:
        return Normality(1.0, 1.0, int(d.size))
    r = ss.shapiro(d)
    return Normality(float(r.statistic), float(r.pvalue), int(d.size))


def wilcoxon_one_tailed(a, b, *, alternative: str) -> Wilcoxon:
    """Wilcoxon signed-rank test of a − b (robustness check of the t-test)."""
    a, b = _arr(a, "a"), _arr(b, "b")
    d = a - b
    if np.all(d == 0):
        return Wilcoxon(float("nan"), 1.0, alternative)
    r = ss.wilcoxon(a, b, alternative=alternative)
    return Wilcoxon(float(r.statistic), float(r.pvalue), alternative)


def adjust(p, *, method: str, m: int | None = None) -> list:
    """Family-wise adjusted p-values of the tests ``p`` (in their order).

    ``bonferroni``: min(1, m·p); ``holm``: the step-down maxima of min(1, (m − i)·p₍ᵢ₎);
    ``none``: p. ``m`` (≥ len(p)) is the number of tests the correction counts, for a
    family whose α also covers tests outside it (the paper halves H1's α because its data
    serve H2 too)."""
    p = [float(x) for x in p]
    m = len(p) if m is None else int(m)
    if m < len(p):
        raise ValueError(f"m: expected at least the family's {len(p)} tests, got {m}")
    if method == "none":
        return p
    if method == "bonferroni":
        return [min(1.0, m * x) for x in p]
    if method == "holm":
        order = sorted(range(len(p)), key=lambda i: p[i])
        out, running = [0.0] * len(p), 0.0
        for rank, i in enumerate(order):
            running = max(running, min(1.0, (m - rank) * p[i]))
            out[i] = running
        return out
    raise ValueError(f"correction: expected 'bonferroni', 'holm' or 'none', got {method!r}")
