"""python-control as a test oracle for our numerics (issue 16 §6), the way statsmodels checks
the statistics: the runtime stays on scipy (python-control would pull matplotlib into
``controllers/``), and these tests say it agrees with the reference library."""
import control
import numpy as np
import pytest
import scipy.linalg

from controllers import PAPER_PARAMS, PUBLISHED, discretize, lqr, system_matrices
from controllers.game import PAPER_GLOBAL_COST, global_cost
from controllers.lisc import extended_system


def _random_system(rng, n=4, m=2):
    while True:
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        if np.linalg.matrix_rank(control.ctrb(A, B)) == n:
            return A, B


@pytest.mark.parametrize("seed", range(5))
def test_lqr_matches_control_lqr(seed):
    rng = np.random.default_rng(seed)
    A, B = _random_system(rng)
    Q = np.diag(rng.uniform(0.1, 5, 4))
    R = np.diag(rng.uniform(0.1, 2, 2))
    ours = lqr(A, B, Q, R)
    K, P, _ = control.lqr(A, B, Q, R)
    np.testing.assert_allclose(ours.K, K, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(ours.P, P, rtol=1e-8, atol=1e-9)


def test_lqr_on_the_paper_system():
    m = system_matrices(PAPER_PARAMS)
    # both players' inputs (the vehicle's alone cannot move the arm's states)
    Q, R = np.asarray(PUBLISHED.Q_a_FI), np.diag([1.0, 1.45, 1.35])
    ours = lqr(m.A, m.B, Q, R)
    K, P, _ = control.lqr(m.A, m.B, Q, R)
    np.testing.assert_allclose(ours.K, K, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("dt", [0.04, 0.01, 0.2])
def test_zoh_discretisation_matches_c2d(dt):
    m = system_matrices(PAPER_PARAMS)
    d = discretize(m.A, m.B, dt)
    sysd = control.c2d(control.ss(m.A, m.B, np.eye(4), np.zeros((4, 3))), dt, method="zoh")
    np.testing.assert_allclose(d.Ad, sysd.A, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(d.Bd, sysd.B, rtol=1e-12, atol=1e-13)


def test_extended_system_controllability_against_ctrb():
    # erratum 4: the LISC extended system has uncontrollable modes; our reproduction row's
    # rank (built by hand) is the rank of python-control's controllability matrix
    m = system_matrices(PAPER_PARAMS)
    Ae, Be = extended_system(m, PUBLISHED.Xi_a)
    ours = np.hstack([np.linalg.matrix_power(Ae, k) @ Be for k in range(Ae.shape[0])])
    assert np.linalg.matrix_rank(ours) == np.linalg.matrix_rank(control.ctrb(Ae, Be))
    assert np.linalg.matrix_rank(control.ctrb(Ae, Be)) < Ae.shape[0]


def test_global_cost_is_half_the_squared_h2_norm():
    # J_g = ½ tr P_g with x0 ~ N(0, I) is ½‖G‖₂² of ẋ = A_c x + w, z = W^{1/2} x,
    # W = Q_g + Kᵀ R_g K (eq. glob_cost_w_param, erratum 9's default)
    m = system_matrices(PAPER_PARAMS)
    # a stabilising stacked gain [K_a; K_h] of both players (3×4)
    K = lqr(m.A, m.B, np.diag([5.0, 1.0, 2.0, 1.0]), np.diag([1.0, 2.0, 2.0])).K
    A_c = m.A - m.B @ K
    W = PAPER_GLOBAL_COST.Q + K.T @ PAPER_GLOBAL_COST.R @ K
    C = np.real(scipy.linalg.sqrtm(W))
    h2 = control.norm(control.ss(A_c, np.eye(4), C, np.zeros((4, 4))), p=2)
    assert global_cost(A_c, K) == pytest.approx(0.5 * h2 ** 2, rel=1e-8)
