"""The cooperation state's three methods (SPEC erratum 3, docs/paper-errata.md erratum 10)."""
import numpy as np
import pytest

from controllers import (PUBLISHED, XI_METHODS, cooperation_state, reconstruction_error,
                         system_matrices)
from controllers.game import published_fi_nash


@pytest.fixture(scope="module")
def loop():
    m = system_matrices()
    nash = published_fi_nash(m)
    return m, np.vstack(nash.K)


def _xi(cs):
    return np.hstack([cs.Xi_a, cs.Xi_h])


# The figures SPEC erratum 3 states, along the Nash loop of the printed Q_a_FI with the
# printed P_p, Q_p; tolerance 0.005 (they are printed to 2–3 digits).
@pytest.mark.parametrize("method, expected", [("paper", 1.016), ("costate", 0.33),
                                              ("least-squares", 0.19)])
def test_reconstruction_errors_along_the_nash_loop(loop, method, expected):
    m, K = loop
    cs = cooperation_state(m.A, m.B, PUBLISHED.P_p, PUBLISHED.Q_p, method=method, K=K)
    assert cs.method == method
    tol = 0.005 if method == "paper" else 0.01
    assert abs(reconstruction_error(m.A, m.B, K, _xi(cs)) - expected) < tol


def test_paper_method_reproduces_the_printed_xi_and_is_worse_than_zero(loop):
    m, K = loop
    cs = cooperation_state(m.A, m.B, PUBLISHED.P_p, PUBLISHED.Q_p)
    np.testing.assert_allclose(cs.Xi_a, PUBLISHED.Xi_a, atol=3e-3)
    np.testing.assert_allclose(cs.Xi_h, PUBLISHED.Xi_h, atol=3e-3)
    assert reconstruction_error(m.A, m.B, K, _xi(cs)) > reconstruction_error(
        m.A, m.B, K, np.zeros((2, 3))) == pytest.approx(1.0)


def test_least_squares_is_the_minimum(loop, rng):
    """No perturbation of the least-squares Ξ reconstructs better (it solves the normal
    equations of a convex quadratic)."""
    m, K = loop
    ls = _xi(cooperation_state(m.A, m.B, None, None, method="least-squares", K=K))
    e0 = reconstruction_error(m.A, m.B, K, ls)
    for _ in range(50):
        d = rng.normal(scale=1e-2, size=ls.shape)
        assert reconstruction_error(m.A, m.B, K, ls + d) > e0


def test_bad_method_and_missing_gain_are_named(loop):
    m, K = loop
    with pytest.raises(ValueError, match="method"):
        cooperation_state(m.A, m.B, PUBLISHED.P_p, PUBLISHED.Q_p, method="guess")
    with pytest.raises(ValueError, match="K:"):
        cooperation_state(m.A, m.B, None, None, method="least-squares")
    assert set(XI_METHODS) == {"paper", "costate", "least-squares"}
