"""Statistics against statsmodels (to 1e-10) and the TOST decision rule (SPEC erratum 8)."""
import numpy as np
import pytest
from hypothesis import given, strategies as st
from statsmodels.stats.power import TTestPower
from statsmodels.stats.weightstats import DescrStatsW, ttost_paired

from study.analysis import statistics as stt


@pytest.mark.parametrize("seed", range(8))
def test_paired_t_matches_statsmodels(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    a = rng.normal(0.35, 0.2, n)
    b = a + rng.normal(0.1, 0.15, n)
    for alt, sm_alt in (("less", "smaller"), ("greater", "larger")):
        ours = stt.paired_one_tailed(a, b, alternative=alt, alpha=0.01)
        t, p, df = DescrStatsW(a - b).ttest_mean(0.0, alternative=sm_alt)
        assert ours.t == pytest.approx(t, abs=1e-10)
        assert ours.p == pytest.approx(p, abs=1e-10)
        assert ours.df == df


@pytest.mark.parametrize("seed", range(8))
def test_tost_matches_statsmodels(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(5, 40))
    x1 = rng.normal(0.33, 0.2, n)
    x2 = x1 + rng.normal(rng.uniform(-0.1, 0.1), 0.08, n)
    low, upp = -0.1, 0.1
    ours = stt.tost_paired(x1, x2, low, upp, alpha=0.05)
    p, (t1, p1, df1), (t2, p2, df2) = ttost_paired(x1, x2, low, upp)
    assert ours.p_lower == pytest.approx(p1, abs=1e-10)
    assert ours.p_upper == pytest.approx(p2, abs=1e-10)
    assert ours.t_lower == pytest.approx(t1, abs=1e-10)
    assert ours.t_upper == pytest.approx(t2, abs=1e-10)
    assert ours.p == pytest.approx(p, abs=1e-10)
    lo, hi = DescrStatsW(x1 - x2).tconfint_mean(alpha=0.10)
    assert [ours.ci.lo, ours.ci.hi] == pytest.approx([lo, hi], abs=1e-10)
    assert ours.equivalent == (p1 < 0.05 and p2 < 0.05)


def test_tost_paper_p_values_are_not_equivalence():
    # Erratum 8: one p above α means no equivalence, whatever the other one is.
    rng = np.random.default_rng(1)
    x1 = rng.normal(0.33, 0.2, 16)
    x2 = x1 + rng.normal(0.02, 0.3, 16)  # noisy: wide CI
    r = stt.tost_paired(x1, x2, -0.1, 0.1, alpha=0.05)
    assert max(r.p_lower, r.p_upper) > 0.05
    assert r.equivalent is False


@given(st.integers(0, 10_000), st.floats(0.01, 0.5), st.integers(4, 30))
def test_tost_decision_equals_ci_inside_bounds(seed, bound, n):
    # p-value/CI duality: both one-sided p < α ⇔ the (1 − 2α) CI is inside the bounds.
    rng = np.random.default_rng(seed)
    x1 = rng.normal(0, 1, n)
    x2 = x1 + rng.normal(rng.uniform(-0.3, 0.3), 0.2, n)
    r = stt.tost_paired(x1, x2, -bound, bound, alpha=0.05)
    inside = -bound < r.ci.lo and r.ci.hi < bound
    assert r.equivalent == inside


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
    assert r.dz == pytest.approx(d.mean() / d.std(ddof=1), abs=1e-12)
    lo, hi = r.ci.lo, r.ci.hi
    assert lo < r.dz < hi
    # the CI bounds are where the observed t sits at the 97.5 % / 2.5 % points
    import scipy.stats as ss
    t = r.dz * np.sqrt(25)
    assert ss.nct.cdf(t, 24, lo * 5) == pytest.approx(0.975, abs=1e-8)
    assert ss.nct.cdf(t, 24, hi * 5) == pytest.approx(0.025, abs=1e-8)


def test_descriptives_and_bad_input():
    d = stt.descriptives([1.0, 2.0, 3.0])
    assert d == {"n": 3, "mean": 2.0, "sd": 1.0}
    with pytest.raises(ValueError):
        stt.paired_one_tailed([1, 2], [1, 2, 3], alternative="less", alpha=0.01)
    with pytest.raises(ValueError):
        stt.tost_paired([1, 2, 3], [1, 2, float("nan")], -1, 1, alpha=0.05)


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.10])
def test_one_sided_interval_of_h1_is_the_test_at_its_level(alpha):
    # the one-sided (1 − α) bound of mean(a − b) excludes 0 exactly when p < α (duality),
    # and it matches statsmodels' one-sided interval
    rng = np.random.default_rng(int(alpha * 1000))
    for _ in range(20):
        a = rng.normal(0.3, 0.2, 14)
        b = a + rng.normal(0.05, 0.15, 14)
        r = stt.paired_one_tailed(a, b, alternative="less", alpha=alpha)
        assert r.ci.sided == "upper" and r.ci.level == pytest.approx(1 - alpha)
        assert (r.ci.hi < 0) == (r.p < alpha) == r.supported
        _, hi = DescrStatsW(a - b).tconfint_mean(alpha=2 * alpha)
        assert r.ci.hi == pytest.approx(hi, abs=1e-12)
        # d_z's one-sided lower bound at the same level: nct.cdf(t; n−1, δ_lo) = 1 − α
        import scipy.stats as ss
        t = r.effect.dz * np.sqrt(14)
        assert ss.nct.cdf(t, 13, r.effect.ci.lo * np.sqrt(14)) == pytest.approx(1 - alpha, abs=1e-8)
        assert r.effect.ci.hi == float("inf") and r.effect.ci.level == pytest.approx(1 - alpha)


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.10])
def test_tost_interval_level_follows_alpha(alpha):
    rng = np.random.default_rng(7)
    x1 = rng.normal(0.33, 0.2, 20)
    x2 = x1 + rng.normal(0.0, 0.05, 20)
    r = stt.tost_paired(x1, x2, -0.1, 0.1, alpha=alpha)
    lo, hi = DescrStatsW(x1 - x2).tconfint_mean(alpha=2 * alpha)
    assert (r.ci.lo, r.ci.hi) == pytest.approx((lo, hi), abs=1e-12)
    assert r.ci.level == pytest.approx(1 - 2 * alpha) and r.to_dict()["ci_level"] == r.ci.level
    assert r.equivalent == (-0.1 < r.ci.lo and r.ci.hi < 0.1)
    assert r.decision == ("equivalence shown" if r.equivalent else "equivalence not shown")


def test_adjust_matches_statsmodels_multipletests():
    from statsmodels.stats.multitest import multipletests
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.uniform(0, 0.2, int(rng.integers(1, 6)))
        for method, sm in (("bonferroni", "bonferroni"), ("holm", "holm")):
            ours = stt.adjust(p, method=method)
            ref = multipletests(p, alpha=0.05, method=sm)[1]
            assert ours == pytest.approx(list(ref), abs=1e-12)
    assert stt.adjust([0.004], method="bonferroni", m=2) == [0.008]   # the paper's halving
    with pytest.raises(ValueError):
        stt.adjust([0.1, 0.2], method="bonferroni", m=1)
    with pytest.raises(ValueError):
        stt.adjust([0.1], method="sidak")


def test_tost_power_exact_against_simulation():
    # the numerical integral against 200,000 simulated studies (seed 0), to 0.005
    rng = np.random.default_rng(0)
    n, sd, mu, low, upp, alpha = 16, 0.2, -0.02, -0.1, 0.1, 0.05
    exact = stt.tost_power(n, sd_diff=sd, mean_diff=mu, low=low, upp=upp, alpha=alpha)
    d = rng.normal(mu, sd, (200_000, n))
    m, s = d.mean(1), d.std(1, ddof=1)
    import scipy.stats as ss
    c = ss.t.ppf(1 - alpha, n - 1) * s / np.sqrt(n)
    sim = np.mean((m - c > low) & (m + c < upp))
    assert exact == pytest.approx(sim, abs=0.005)
    need = stt.n_for_tost(sd_diff=sd, mean_diff=mu, low=low, upp=upp, alpha=alpha)
    kw = dict(sd_diff=sd, mean_diff=mu, low=low, upp=upp, alpha=alpha)
    assert stt.tost_power(need, **kw) >= 0.8 > stt.tost_power(need - 1, **kw)
    assert stt.n_for_tost(sd_diff=sd, mean_diff=0.15, low=low, upp=upp, alpha=alpha) is None
