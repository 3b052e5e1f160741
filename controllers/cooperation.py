"""Step 3: the cooperation state (paper: "Design of the CS", eq. coop_state_B).

Three ways to form ``Ξ`` (SPEC erratum 3, ``docs/paper-errata.md`` erratum 10):

* ``"paper"``: rows (d_m, dα) of ``+[P A + Q − Aᵀ P]† P B``. This is what reproduces the
  printed Ξ (from the paper's costate equation λ̇ = −Qx + Aᵀλ, whose sign is wrong, with the
  printed leading minus dropped). Along the Nash closed loop it reconstructs [d_m, dα] worse
  than Ξ = 0 (relative RMS error 1.017 at the paper set).
* ``"costate"``: the same derivation with the correct costate λ̇ = −Qx − Aᵀλ:
  ``−[P A + Aᵀ P + Q]† P B`` (relative RMS error 0.33).
* ``"least-squares"``: the Ξ that minimises the expected squared reconstruction error
  along a given closed loop ``ẋ = (A − B K) x``, ``x0 ~ N(0, Σ0)`` (0.18).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import scipy.linalg

from ._validation import DesignError, as_matrix, check_shape, check_square

__all__ = ["CooperationState", "cooperation_state", "reconstruction_error", "XI_METHODS"]

#: The ways to form Ξ (module docstring).
XI_METHODS = ("paper", "costate", "least-squares")


@dataclasses.dataclass(frozen=True)
class CooperationState:
    """``x_κ = Ξ_a u_a + Ξ_h u_h`` (eq. linCooperation_state).

    Attributes
    ----------
    Xi_a : (k, p_a) ndarray
    Xi_h : (k, p_h) ndarray
    full : (n, p_a + p_h) ndarray, the map for every state (the rows kept are ``rows``)
    rows : tuple of int, the non-measurable states that were kept
    method : str, one of :data:`XI_METHODS`
    """

    Xi_a: np.ndarray
    Xi_h: np.ndarray
    full: np.ndarray
    rows: tuple
    method: str = "paper"


def _gramian(A_cl, Sigma0):
    """``W = ∫₀^∞ e^{A_cl t} Σ0 e^{A_clᵀ t} dt`` (the closed loop must be Hurwitz)."""
    if np.linalg.eigvals(A_cl).real.max() >= 0:
        raise DesignError("cooperation state: the closed loop A − B K is not Hurwitz")
    W = scipy.linalg.solve_continuous_lyapunov(A_cl, -Sigma0)
    return (W + W.T) / 2


def reconstruction_error(A, B, K, Xi, *, rows: Sequence[int] = (0, 1), Sigma0=None) -> float:
    """Relative RMS error of ``x̂_rows = Ξ u`` along ``ẋ = (A − B K) x``, ``u = −K x``.

    .. math::
        e = \\left(\\frac{\\mathbb{E}\\int_0^\\infty \\lVert x_r - Ξ u\\rVert^2 dt}
                       {\\mathbb{E}\\int_0^\\infty \\lVert x_r\\rVert^2 dt}\\right)^{1/2}
          = \\left(\\frac{\\operatorname{tr}\\,(S + ΞK) W (S + ΞK)^T}
                       {\\operatorname{tr}\\,S W S^T}\\right)^{1/2}

    with ``S`` the row selector and ``W`` the closed loop's Gramian for ``x0 ~ N(0, Σ0)``
    (default I). ``Ξ = 0`` gives 1.

    Parameters
    ----------
    A : (n, n), B : (n, m), K : (m, n), Xi : (k, m) array_like
    """
    A = as_matrix(A, "A")
    n = check_square(A, "A")
    B, K, Xi = as_matrix(B, "B"), as_matrix(K, "K"), as_matrix(Xi, "Xi")
    m = B.shape[1]
    check_shape(K, (m, n), "K")
    rows = [int(r) for r in rows]
    check_shape(Xi, (len(rows), m), "Xi")
    S = np.eye(n)[rows]
    W = _gramian(A - B @ K, np.eye(n) if Sigma0 is None else as_matrix(Sigma0, "Sigma0"))
    E = S + Xi @ K
    return float(np.sqrt(np.trace(E @ W @ E.T) / np.trace(S @ W @ S.T)))


def cooperation_state(A, B, P, Q, *, p_a: int = 1, rows: Sequence[int] = (0, 1),
                      method: str = "paper", K=None, Sigma0=None) -> CooperationState:
    """Matrices of the cooperation state.

    .. math::
        \\text{paper:}\\quad & Ξ = S\\,[P A + Q - A^T P]^{\\dagger} P B \\\\
        \\text{costate:}\\quad & Ξ = -S\\,[P A + A^T P + Q]^{\\dagger} P B \\\\
        \\text{least-squares:}\\quad & Ξ = -S\\,W K^T (K W K^T)^{-1},\\quad
            W = \\textstyle\\int_0^\\infty e^{(A-BK)t} Σ_0 e^{(A-BK)^T t} dt

    ``S`` selects ``rows`` (default d_m, dα); ``[Ξ_a Ξ_h]`` are the first ``p_a`` and the
    remaining columns. ``†`` is the Moore–Penrose inverse. *paper* reproduces the printed Ξ
    (its costate has the wrong sign and the printed leading minus is dropped, SPEC erratum
    3); *costate* is the same derivation with the correct costate λ̇ = −Qx − Aᵀλ;
    *least-squares* minimises :func:`reconstruction_error` along the closed loop of ``K``
    (the normal equations of ``min_Ξ tr (S + ΞK) W (S + ΞK)ᵀ``).

    Parameters
    ----------
    A : (n, n), B : (n, p_a + p_h), P : (n, n), Q : (n, n) array_like (P, Q: the potential
        game's Riccati solution and state weight; unused by least-squares)
    p_a : int, keyword-only, the automation's input count (the first columns of B)
    rows : the non-measurable states, keyword-only (default d_m, dα)
    method : one of :data:`XI_METHODS`
    K : (p_a + p_h, n) array_like, the closed loop's gain stack (least-squares only)
    Sigma0 : (n, n), the covariance of x0 (least-squares only; default I)

    Raises
    ------
    ValueError : a wrong shape, an unknown method, least-squares without K
    DesignError : least-squares along a closed loop that is not Hurwitz

    Examples
    --------
    The paper's printed P_p, Q_p give the printed Ξ (SPEC erratum 3):

    >>> from controllers.published import PUBLISHED
    >>> from controllers.model import system_matrices
    >>> s = system_matrices()
    >>> cs = cooperation_state(s.A, s.B, PUBLISHED.P_p, PUBLISHED.Q_p)
    >>> bool(abs(cs.Xi_a - PUBLISHED.Xi_a).max() < 3e-3)
    True
    """
    if method not in XI_METHODS:
        raise ValueError(f"method: expected one of {list(XI_METHODS)}, got {method!r}")
    A = as_matrix(A, "A")
    n = check_square(A, "A")
    B = as_matrix(B, "B")
    if B.shape[0] != n or not (0 < p_a < B.shape[1]):
        raise ValueError(f"B: expected ({n}, m) with m > p_a = {p_a}, found {B.shape}")
    rows = tuple(int(r) for r in rows)
    if method == "least-squares":
        if K is None:
            raise ValueError("K: least-squares needs the closed loop's gain stack")
        K = as_matrix(K, "K")
        check_shape(K, (B.shape[1], n), "K")
        W = _gramian(A - B @ K, np.eye(n) if Sigma0 is None else as_matrix(Sigma0, "Sigma0"))
        full = -W @ K.T @ np.linalg.inv(K @ W @ K.T)
    else:
        P = as_matrix(P, "P")
        check_shape(P, (n, n), "P")
        Q = as_matrix(Q, "Q")
        check_shape(Q, (n, n), "Q")
        if method == "paper":
            full = np.linalg.pinv(P @ A + Q - A.T @ P) @ P @ B
        else:
            full = -np.linalg.pinv(P @ A + A.T @ P + Q) @ P @ B
    sel = full[list(rows)]
    return CooperationState(Xi_a=sel[:, :p_a], Xi_h=sel[:, p_a:], full=full, rows=rows,
                            method=method)
