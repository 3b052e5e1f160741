import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, strategies as st
from hypothesis.extra import numpy as hnp

from controllers import DesignError, coupled_residual, feedback_nash, lqr, system_matrices
from controllers.nash import best_response_gain
from controllers.published import PUBLISHED
from controllers.game import published_fi_nash, split_R_a

R_GAME = [[*split_R_a(PUBLISHED.R_a_FI)], [np.zeros((1, 1)), np.diag([1.05, 0.9])]]
Q_H = np.diag([4.5, 1.0, 0.5, 0.5])


def test_paper_game_nash_gain():
    # SPEC erratum 5: K_a ≈ [1.369, −0.082, 0.859, 1.504], tolerance 0.005 (issue 2).
    m = system_matrices()
    r = feedback_nash(m.A, [m.B_a, m.B_h], [PUBLISHED.Q_a_FI, Q_H], R_GAME)
    np.testing.assert_allclose(r.K[0], [[1.369, -0.082, 0.859, 1.504]], atol=0.005)
    assert r.residual < 1e-9
    eig = np.sort_complex(r.closed_loop_eigs)
    np.testing.assert_allclose(eig.real, [-7.01, -1.48, -0.60, -0.60], atol=0.01)
    np.testing.assert_allclose(np.abs(eig.imag), [0, 0, 0.48, 0.48], atol=0.01)
    assert r.start == "lqr"


def test_independent_residual_check():
    # Plug the solution into the coupled equations here, not through the solver's own code.
    m = system_matrices()
    Q = [PUBLISHED.Q_a_FI, Q_H]
    r = feedback_nash(m.A, [m.B_a, m.B_h], Q, R_GAME)
    Ka, Kh = r.K
    Ac = m.A - m.B_a @ Ka - m.B_h @ Kh
    res_a = Ac.T @ r.P[0] + r.P[0] @ Ac + Q[0] + Ka.T @ Ka
    res_h = Ac.T @ r.P[1] + r.P[1] @ Ac + Q[1] + Kh.T @ R_GAME[1][1] @ Kh
    assert np.abs(res_a).max() < 1e-9 * max(1, np.abs(r.P[0]).max() * 10)
    assert np.abs(res_h).max() < 1e-9 * max(1, np.abs(r.P[1]).max() * 10)
    np.testing.assert_allclose(Ka, m.B_a.T @ r.P[0], rtol=1e-12)


def test_one_player_game_is_lqr(rng):
    A = rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    Q = np.eye(3) * 2
    R = np.diag([1.0, 3.0])
    r = feedback_nash(A, [B], [Q], [[R]])
    ref = lqr(A, B, Q, R)
    np.testing.assert_allclose(r.P[0], ref.P, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(r.K[0], ref.K, rtol=1e-9, atol=1e-11)


# Engwerda's scalar game with three stabilising equilibria.
SCALAR = dict(a=2.669, S1=0.215, S2=1.633, q1=1.383, q2=0.196)
EQUILIBRIA = [(0.26, 3.24), (8.58, 1.12), (24.55, 0.04)]


def _scalar_game():
    b1, b2 = np.sqrt(SCALAR["S1"]), np.sqrt(SCALAR["S2"])
    return ([[SCALAR["a"]]], [[[b1]], [[b2]]], [[[SCALAR["q1"]]], [[SCALAR["q2"]]]],
            [[[[1.0]], [[0.0]]], [[[0.0]], [[1.0]]]], b1, b2)


@pytest.mark.parametrize("p", EQUILIBRIA)
def test_scalar_game_warm_start_finds_each_equilibrium(p):
    A, B, Q, R, b1, b2 = _scalar_game()
    # Warm start 10 % away from the equilibrium: the solver must land on that one.
    K0 = [[[b1 * p[0] * 1.1]], [[b2 * p[1] * 0.9]]]
    r = feedback_nash(A, B, Q, R, K0=K0)
    assert r.start == "K0"
    # The issue prints the equilibria rounded ("≈"); we find (0.2614, 3.2371),
    # (8.5685, 1.1198), (24.5251, 0.0372) with residual < 1e-15: tolerance 0.05.
    assert r.P[0][0, 0] == pytest.approx(p[0], abs=0.05)
    assert r.P[1][0, 0] == pytest.approx(p[1], abs=0.05)
    assert r.residual < 1e-9
    assert r.A_cl[0, 0] < 0


def test_scalar_game_equilibria_are_distinct():
    A, B, Q, R, b1, b2 = _scalar_game()
    found = {round(feedback_nash(A, B, Q, R, K0=[[[b1 * p[0]]], [[b2 * p[1]]]]).P[0][0, 0], 2)
             for p in EQUILIBRIA}
    assert len(found) == 3


def test_no_stabilising_equilibrium_raises():
    # An unstable mode no player can reach: no stabilising equilibrium exists.
    A = np.diag([1.0, -1.0])
    B = [np.array([[0.0], [1.0]]), np.array([[0.0], [0.5]])]
    Q = [np.eye(2), np.eye(2)]
    R = [[np.eye(1), np.zeros((1, 1))], [np.zeros((1, 1)), np.eye(1)]]
    with pytest.raises(DesignError, match="stabilis"):
        feedback_nash(A, B, Q, R)


def test_destabilising_warm_start_raises():
    A, B, Q, R, b1, b2 = _scalar_game()
    with pytest.raises(DesignError, match="K0"):
        feedback_nash(A, B, Q, R, K0=[[[0.0]], [[0.0]]])


@pytest.mark.parametrize("bad,match", [
    (dict(Q=[np.eye(2)]), "Q: expected 2"),
    (dict(R=[[np.eye(1)]]), "R: expected"),
    (dict(B=[np.ones((3, 1)), np.ones((2, 1))]), r"B\[0\]: expected 2 rows"),
])
def test_bad_arguments(bad, match):
    args = dict(A=np.zeros((2, 2)), B=[np.ones((2, 1)), np.ones((2, 1))],
                Q=[np.eye(2), np.eye(2)], R=[[np.eye(1), np.zeros((1, 1))],
                                             [np.zeros((1, 1)), np.eye(1)]])
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        feedback_nash(args["A"], args["B"], args["Q"], args["R"])


@st.composite
def two_player_games(draw):
    n = draw(st.integers(2, 4))
    m1 = draw(st.integers(1, 2))
    m2 = draw(st.integers(1, 2))
    el = st.floats(-2, 2, allow_nan=False)
    A = draw(hnp.arrays(float, (n, n), elements=el))
    B1 = draw(hnp.arrays(float, (n, m1), elements=el))
    B2 = draw(hnp.arrays(float, (n, m2), elements=el))
    M1 = draw(hnp.arrays(float, (n, n), elements=el))
    M2 = draw(hnp.arrays(float, (n, n), elements=el))
    r1 = draw(st.floats(0.2, 5))
    r2 = draw(st.floats(0.2, 5))
    Bt = np.hstack([B1, B2])
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ Bt for k in range(n)])
    assume(np.linalg.matrix_rank(ctrb, tol=1e-6) == n)  # stabilisable (controllable) jointly
    Q1 = M1 @ M1.T + 0.1 * np.eye(n)
    Q2 = M2 @ M2.T + 0.1 * np.eye(n)
    R = [[r1 * np.eye(m1), np.zeros((m2, m2))], [np.zeros((m1, m1)), r2 * np.eye(m2)]]
    return A, [B1, B2], [Q1, Q2], R


@given(two_player_games())
def test_property_random_games(game):
    A, B, Q, R = game
    try:
        r = feedback_nash(A, B, Q, R)
    except DesignError:
        assume(False)  # a controllable game need not have a stabilising equilibrium
        return
    assert coupled_residual(A, B, Q, R, r.P) < 1e-9
    for Pi in r.P:
        assert np.abs(Pi - Pi.T).max() <= 1e-12 * max(1.0, np.abs(Pi).max())
    assert np.linalg.eigvals(A - B[0] @ r.K[0] - B[1] @ r.K[1]).real.max() < 0
    for i in range(2):  # each gain is the player's best response (an independent CARE)
        Ki, _ = best_response_gain(A, B, Q, R, r.K, i)
        np.testing.assert_allclose(Ki, r.K[i], rtol=1e-6, atol=1e-8)


def test_best_response_rejects_a_silently_wrong_care(monkeypatch):
    """scipy's CARE can return a non-stabilising or inaccurate P without raising (issue 13
    §5: P ≈ 4e8 with residual 1 was seen): best_response_gain checks and raises."""

    from controllers.published import PUBLISHED
    m = system_matrices()
    nash = published_fi_nash(m)
    B = [m.B_a, m.B_h]
    Q = [np.asarray(PUBLISHED.Q_a_FI), np.eye(4)]
    R = [[*split_R_a(PUBLISHED.R_a_FI)], [np.zeros((1, 1)), np.diag([1.05, 0.9])]]
    best_response_gain(m.A, B, Q, R, nash.K, 0)          # the real one passes
    monkeypatch.setattr(scipy.linalg, "solve_continuous_are",
                        lambda *a, **k: 4e8 * np.eye(4))
    with pytest.raises(DesignError, match="best response"):
        best_response_gain(m.A, B, Q, R, nash.K, 0)


@pytest.mark.slow
def test_hard_games_cold_start_never_returns_a_wrong_root():
    """The seeded hard set (tests/controllers/hard_games.py: rank-1 Q, R over 3 decades,
    strong cross-weights). Measured: 83/100 solved on an Intel Xeon (76 with the team-LQR
    start alone, 7 more by the fallbacks), 82/100 on an AMD EPYC (OpenBLAS picks its kernels
    per CPU and a borderline game flips), 0 of them wrong by an independent best-response
    check on either. Since sweeps that stall go to Newton at once (20 sweeps without a 0.1 %
    better residual): 84/100 on the Xeon, in 34 % less CPU time (49 s against 75 s). The
    floor is the lowest count less two: no CPU fails it, a regression of the fallbacks
    does."""
    from tests.controllers.hard_games import hard_games, is_stabilising_nash
    solved = 0
    for A, B, Q, R in hard_games():
        try:
            r = feedback_nash(A, B, Q, R)
        except DesignError:
            continue
        solved += 1
        assert is_stabilising_nash(A, B, Q, R, r.P, r.K)
    assert solved >= 80, solved


def test_best_response_of_a_player_without_input():
    """A player whose B_i is 0 (hypothesis found it): the balanced CARE was inaccurate
    (residual > 1e-6) though the equation is a plain Lyapunov one; the gain is 0."""
    A = np.array([[0.09375, 0.03125, 0.03125], [0, 0, 0.328125], [0, 0.03125, 0]])
    B = [np.zeros((3, 1)), np.array([[1.0], [0.25], [0.0]])]
    Q = [0.1 * np.eye(3), 0.1 * np.eye(3)]
    R = [[np.eye(1), np.zeros((1, 1))], [np.zeros((1, 1)), np.eye(1)]]
    r = feedback_nash(A, B, Q, R)
    K0, P0 = best_response_gain(A, B, Q, R, r.K, 0)
    np.testing.assert_array_equal(K0, np.zeros((1, 3)))
    np.testing.assert_allclose(P0, r.P[0], rtol=1e-8, atol=1e-10)
