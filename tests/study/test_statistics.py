"""Statistics against statsmodels (to 1e-10) and the TOST decision rule (SPEC erratum 8)."""
import numpy as np
import pytest
from hypothesis import given, strategies as st
from statsmodels.stats.power import TTestPower
from statsmodels.stats.weightstats import DescrStatsW, ttost_paired

from study import statistics as stt


@pytest.mark.parametrize("seed", range(8))
def test_paired_t_matches_statsmodels(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    a = rng.normal(0.35, 0.2, n)
    b = a + rng.normal(0.1, 0.15, n)
    for alt, sm_alt in (("less", "smaller"), ("greater", "larger")):
        ours = stt.paired_one_tailed(a, b, alternative=alt, alpha=0.01)
        t, p, df = DescrStatsW(a - b).ttest_mean(0.0, alternative=sm_alt)
        assert ours["t"] == pytest.approx(t, abs=1e-10)
        assert ours["p"] == pytest.approx(p, abs=1e-10)
        assert ours["df"] == df


@pytest.mark.parametrize("seed", range(8))
def test_tost_matches_statsmodels(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(5, 40))
    x1 = rng.normal(0.33, 0.2, n)
    x2 = x1 + rng.normal(rng.uniform(-0.1, 0.1), 0.08, n)
    low, upp = -0.1, 0.1
    ours = stt.tost_paired(x1, x2, low, upp, alpha=0.05)
    p, (t1, p1, df1), (t2, p2, df2) = ttost_paired(x1, x2, low, upp)
    assert ours["p_lower"] == pytest.approx(p1, abs=1e-10)
    assert ours["p_upper"] == pytest.approx(p2, abs=1e-10)
    assert ours["t_lower"] == pytest.approx(t1, abs=1e-10)
    assert ours["t_upper"] == pytest.approx(t2, abs=1e-10)
    assert ours["p"] == pytest.approx(p, abs=1e-10)
    lo, hi = DescrStatsW(x1 - x2).tconfint_mean(alpha=0.10)
    assert ours["ci90"] == pytest.approx([lo, hi], abs=1e-10)
    assert ours["equivalent"] == (p1 < 0.05 and p2 < 0.05)


def test_tost_paper_p_values_are_not_equivalence():
    # Erratum 8: one p above α means no equivalence, whatever the other one is.
    rng = np.random.default_rng(1)
    x1 = rng.normal(0.33, 0.2, 16)
    x2 = x1 + rng.normal(0.02, 0.3, 16)  # noisy: wide CI
    r = stt.tost_paired(x1, x2, -0.1, 0.1, alpha=0.05)
    assert max(r["p_lower"], r["p_upper"]) > 0.05
    assert r["equivalent"] is False


@given(st.integers(0, 10_000), st.floats(0.01, 0.5), st.integers(4, 30))
def test_tost_decision_equals_ci_inside_bounds(seed, bound, n):
    # p-value/CI duality: both one-sided p < α ⇔ the (1 − 2α) CI is inside the bounds.
    rng = np.random.default_rng(seed)
    x1 = rng.normal(0, 1, n)
    x2 = x1 + rng.normal(rng.uniform(-0.3, 0.3), 0.2, n)
    r = stt.tost_paired(x1, x2, -bound, bound, alpha=0.05)
    inside = -bound < r["ci90"][0] and r["ci90"][1] < bound
    assert r["equivalent"] == inside


@pytest.mark.parametrize("dz,n,alpha", [(0.5, 16, 0.01), (0.8, 10, 0.05), (0.3, 60, 0.01),
                                        (1.2, 6, 0.02)])
def test_power_matches_statsmodels(dz, n, alpha):
    ours = stt.power_one_sided(dz, n, alpha)
    ref = TTestPower().power(effect_size=dz, nobs=n, alpha=alpha, alternative="larger")
    assert ours == pytest.approx(ref, abs=1e-10)
    need = stt.n_for_power(dz, alpha, 0.8)
    assert stt.power_one_sided(dz, need, alpha) >= 0.8 > stt.power_one_sided(dz, need - 1, alpha)
    frac = TTestPower().solve_power(effect_size=dz, alpha=alpha, power=0.8, alternative="larger")
    assert need == int(np.ceil(frac))


def test_effect_size_ci_covers_and_matches_definition():
    rng = np.random.default_rng(5)
    d = rng.normal(0.4, 1.0, 25)
    r = stt.effect_size_dz(d)
    assert r["dz"] == pytest.approx(d.mean() / d.std(ddof=1), abs=1e-12)
    lo, hi = r["ci"]
    assert lo < r["dz"] < hi
    # the CI bounds are where the observed t sits at the 97.5 % / 2.5 % points
    import scipy.stats as ss
    t = r["dz"] * np.sqrt(25)
    assert ss.nct.cdf(t, 24, lo * 5) == pytest.approx(0.975, abs=1e-8)
    assert ss.nct.cdf(t, 24, hi * 5) == pytest.approx(0.025, abs=1e-8)


def test_descriptives_and_bad_input():
    d = stt.descriptives([1.0, 2.0, 3.0])
    assert d == {"n": 3, "mean": 2.0, "sd": 1.0}
    with pytest.raises(ValueError):
        stt.paired_one_tailed([1, 2], [1, 2, 3], alternative="less", alpha=0.01)
    with pytest.raises(ValueError):
        stt.tost_paired([1, 2, 3], [1, 2, float("nan")], -1, 1, alpha=0.05)
