import numpy as np
import pytest

from controllers import (DesignError, PAPER_HUMAN, closed_loop_trajectory, csme,
                         differential_distance, epsilon_bound, estimate_gains, identify_npdg,
                         lemma_bound, system_matrices)
from controllers.noise_study import NoiseStudyConfig, add_noise, noise_study
from controllers.game import published_fi_nash


@pytest.fixture(scope="module")
def game():
    m = system_matrices()
    nash = published_fi_nash(m)
    K = np.vstack(nash.K)
    t = np.arange(0, 10.0001, 0.04)
    X = np.vstack([closed_loop_trajectory(m.A - m.B @ K, 0.1 * np.eye(4)[i], t)
                   for i in range(4)])
    return m, nash, K, X, -X @ K.T


def test_estimate_gains_exact(game):
    m, nash, K, X, U = game
    np.testing.assert_allclose(estimate_gains(X, U), K, atol=1e-10)


def test_lmi_on_exact_nash_gain_recovers_it(game):
    # Issue 2: the CARE of the identified (Q_p, R_p) gives back K̂ within 1e-6.
    m, nash, K, X, U = game
    x_max = np.linalg.norm(X, axis=1).max()
    res = identify_npdg(m.A, [m.B_a, m.B_h], K, nash.P, [np.eye(1), PAPER_HUMAN.R_hh],
                        x_max=x_max, exact=True)
    assert res.solver_status == "optimal"
    assert res.gain_error < 1e-6
    np.testing.assert_allclose(res.K_p, K, atol=1e-6)
    # The LMI's own bounds hold on the returned matrices.
    M = np.zeros((7, 7))
    M[:4, :4], M[4:, 4:] = res.Q_p, res.R_p
    ev = np.linalg.eigvalsh(M)
    assert ev.min() >= 1 - 1e-6 and ev.max() <= res.beta + 1e-6
    assert res.lemma_bound <= res.delta + 1e-6
    # An exact potential game: its closed loop is the game's closed loop.
    assert csme(m.A - m.B @ K, m.A - m.B @ res.K_p) < 1e-6
    sig = differential_distance(X, U, [m.B_a, m.B_h], nash.P, [np.eye(1), PAPER_HUMAN.R_hh],
                                res.P_care, res.R_p)
    assert sig.max() < 1e-6


def test_lmi_infeasible_names_the_deltas(game):
    m, nash, K, X, U = game
    with pytest.raises(DesignError, match="Δ tried: 0.001"):
        identify_npdg(m.A, [m.B_a, m.B_h], K, nash.P, [np.eye(1), PAPER_HUMAN.R_hh],
                      x_max=1.0, exact=True, delta_grid=[0.001, 0.002])


def test_smallest_feasible_delta_by_bisection_is_the_scans_first(game, rng):
    """search="smallest" (the noise study's bisection over one LMI re-solved per Δ) finds
    the Δ the grid scan finds first, with the same solution; infeasible everywhere is a
    DesignError naming the largest Δ; an unknown search is refused."""
    m, nash, K, X, U = game
    R_own = [np.eye(1), PAPER_HUMAN.R_hh]
    K_hat = estimate_gains(add_noise(X, 5.0, rng), add_noise(U, 5.0, rng))
    x_max = float(np.linalg.norm(X, axis=1).max())
    grid = [round(0.05 * k, 10) for k in range(1, 21)]
    scan = identify_npdg(m.A, [m.B_a, m.B_h], K_hat, nash.P, R_own, x_max=x_max,
                         exact=False, delta_grid=grid)
    bis = identify_npdg(m.A, [m.B_a, m.B_h], K_hat, nash.P, R_own, x_max=x_max,
                        exact=False, delta_grid=grid, search="smallest")
    assert scan.delta > grid[0]               # the search has something to find
    assert bis.delta == scan.delta
    below = grid[grid.index(bis.delta) - 1]     # the bisection found it infeasible
    assert below in bis.deltas_tried and grid[-1] in bis.deltas_tried
    np.testing.assert_allclose(bis.R_p, scan.R_p, rtol=0, atol=1e-12)
    with pytest.raises(DesignError, match="largest Δ = 0.002"):
        identify_npdg(m.A, [m.B_a, m.B_h], K, nash.P, R_own, x_max=1.0, exact=True,
                      delta_grid=[0.001, 0.002], search="smallest")
    with pytest.raises(ValueError, match="search"):
        identify_npdg(m.A, [m.B_a, m.B_h], K, nash.P, R_own, x_max=1.0, search="last")


def test_lemma_bound_and_epsilon(game):
    m, nash, K, X, U = game
    lb = lemma_bound([m.B_a, m.B_h], nash.P, nash.P[0], 2.0)
    assert lb == pytest.approx(2.0 * np.linalg.norm(m.B_h.T @ (nash.P[0] - nash.P[1]), 2))
    t = np.linspace(0, 1, 5)
    eps = epsilon_bound(m.A - m.B @ K, m.B, 0.1 * np.ones(4), 0.05, t)
    assert eps[0] == 0 and np.all(np.diff(eps[:3]) > 0)


def test_noisy_identification_degrades_with_noise(game, rng):
    m, nash, K, X, U = game
    cfg = NoiseStudyConfig(seeds=4, snr_db=(5.0, 30.0))
    rows = noise_study(m, nash.K, nash.P, [np.eye(1), PAPER_HUMAN.R_hh], config=cfg, rng=rng)
    lo, hi = rows
    assert lo.n_ok == 4 and hi.n_ok == 4
    assert lo.max_sigma_mean > hi.max_sigma_mean
    assert lo.delta_mean >= hi.delta_mean
    assert hi.max_sigma_mean < 0.01  # 30 dB: close to the exact potential


def test_add_noise_hits_the_snr(rng):
    S = np.column_stack([np.sin(np.linspace(0, 50, 20000)), np.ones(20000) * 3])
    N = add_noise(S, 10.0, rng) - S
    snr = 10 * np.log10(np.mean(S ** 2, axis=0) / np.mean(N ** 2, axis=0))
    np.testing.assert_allclose(snr, [10.0, 10.0], atol=0.1)


def test_lmi_solutions_are_rechecked_in_numpy(paper_design):
    """Every LMI solution is re-checked with numpy (issue 13 §5): the kept one passes, a
    perturbed one is named by the constraint it breaks."""
    from controllers.npdg import _lmi_violation
    from controllers import system_matrices
    n = paper_design.npdg
    m = system_matrices()
    K = np.vstack([paper_design.fisc.K_a, paper_design.fisc.K_h])
    Ac = m.A - m.B @ K
    assert n.solver_status.startswith("optimal")
    assert _lmi_violation(Ac, m.B, K, n.P_p, n.Q_p, n.R_p, n.beta, exact=True) is None
    bad = _lmi_violation(Ac, m.B, K, n.P_p, 0.5 * n.Q_p, n.R_p, n.beta, exact=True)
    assert bad is not None and bad.startswith("(b)")
    bad = _lmi_violation(Ac, m.B, K, 0.5 * n.P_p, 0.5 * n.Q_p, 0.5 * n.R_p, n.beta, exact=True)
    assert bad is not None and "(d)" in bad
