"""The paper's printed numbers against ours, each with its stated tolerance (issue 2)."""
import numpy as np
import pytest

from controllers import (PUBLISHED, cooperation_state, lisc_closed_loop, lqr, system_matrices)
from controllers.game import published_fi_nash


def test_P_p_from_printed_Q_p_R_p():
    # Tolerance 0.005 (max abs entry); measured 0.0030 (SPEC §1).
    m = system_matrices()
    P = lqr(m.A, m.B, PUBLISHED.Q_p, PUBLISHED.R_p).P
    assert np.abs(P - PUBLISHED.P_p).max() < 0.005


def test_cooperation_state_from_printed_P_p():
    # Tolerance 0.003 (max abs entry); measured 0.0023 (SPEC §1, erratum 3).
    m = system_matrices()
    cs = cooperation_state(m.A, m.B, PUBLISHED.P_p, PUBLISHED.Q_p)
    assert np.abs(cs.Xi_a - PUBLISHED.Xi_a).max() < 0.003
    assert np.abs(cs.Xi_h - PUBLISHED.Xi_h).max() < 0.003


def test_cooperation_state_with_the_printed_minus_sign_does_not_reproduce():
    # Erratum 3: the leading minus of eq. coop_state_B flips every entry.
    m = system_matrices()
    cs = cooperation_state(m.A, m.B, PUBLISHED.P_p, PUBLISHED.Q_p)
    assert np.abs(-cs.Xi_a - PUBLISHED.Xi_a).max() > 0.2


def test_published_lisc_closed_loop_is_stable():
    m = system_matrices()
    nash = published_fi_nash(m)
    A = lisc_closed_loop(m, PUBLISHED.K_LI, nash.K[1], PUBLISHED.Xi_a, PUBLISHED.Xi_h)
    assert np.linalg.eigvals(A).real.max() < 0


def test_printed_K_FI_is_not_the_nash_gain_of_printed_weights():
    # Erratum 5: the printed K_FI differs from the Nash gain by more than rounding.
    m = system_matrices()
    nash = published_fi_nash(m)
    assert np.abs(nash.K[0] - PUBLISHED.K_FI).max() > 0.3


def test_printed_Q_p_R_p_violate_the_lmi_bound():
    # Erratum 6: I ⪯ blkdiag(Q_p, R_p) fails for the printed matrices.
    assert np.linalg.eigvalsh(PUBLISHED.Q_p).min() < 1
    assert np.linalg.eigvalsh(PUBLISHED.R_p).min() < 1


def test_printed_A_is_not_stabilisable():
    from controllers import DesignError
    m = system_matrices()
    A = m.A.copy()
    A[2, 3], A[2, 2] = 0.0, 1.25
    with pytest.raises(DesignError):
        lqr(A, m.B, np.eye(4), np.eye(3))


def test_reproduction_lets_unexpected_errors_raise(monkeypatch):
    """A bug must not count as support for an erratum (issue 13 §3): only DesignError means
    'no stabilising solution'."""
    import controllers.reproduction as rep

    def broken(*a, **k):
        raise RuntimeError("a bug")
    monkeypatch.setattr(rep, "lqr", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        rep.reproduction_rows(noise_seeds=2)
