"""Step 3: the cooperation state (paper: "Design of the CS", eq. coop_state_B)."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ._validation import as_matrix, check_shape, check_square

__all__ = ["CooperationState", "cooperation_state"]


@dataclasses.dataclass(frozen=True)
class CooperationState:
    """``x_κ = Ξ_a u_a + Ξ_h u_h`` (eq. linCooperation_state).

    Attributes
    ----------
    Xi_a : (k, p_a) ndarray
    Xi_h : (k, p_h) ndarray
    full : (n, p_a + p_h) ndarray, the whole map ``[PA + Q − AᵀP]† P B``
    rows : tuple of int, the non-measurable states that were kept
    """

    Xi_a: np.ndarray
    Xi_h: np.ndarray
    full: np.ndarray
    rows: tuple


def cooperation_state(A, B, P, Q, *, p_a: int = 1, rows: Sequence[int] = (0, 1)) -> CooperationState:
    """Matrices of the cooperation state from the potential game's (P, Q).

    .. math::
        x = \\left[P A + Q - A^T P\\right]^{\\dagger} P B\\, u,\\qquad
        \\begin{bmatrix}Ξ_a & Ξ_h\\end{bmatrix} = \\text{rows } (d_m, dα) \\text{ of that map}

    The paper's eq. coop_state_B has a leading minus; the printed Ξ are reproduced without
    it, so we use the form above (SPEC erratum 3). ``†`` is the Moore–Penrose inverse
    (``numpy.linalg.pinv``).

    Parameters
    ----------
    A : (n, n), B : (n, p_a + p_h), P : (n, n), Q : (n, n) array_like
    p_a : int, keyword-only, the automation's input count (the first columns of B)
    rows : the non-measurable states, keyword-only (default d_m, dα)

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
    A = as_matrix(A, "A")
    n = check_square(A, "A")
    B = as_matrix(B, "B")
    P = as_matrix(P, "P")
    check_shape(P, (n, n), "P")
    Q = as_matrix(Q, "Q")
    check_shape(Q, (n, n), "Q")
    if B.shape[0] != n or not (0 < p_a < B.shape[1]):
        raise ValueError(f"B: expected ({n}, m) with m > p_a = {p_a}, found {B.shape}")
    G = P @ A + Q - A.T @ P
    full = np.linalg.pinv(G) @ P @ B
    rows = tuple(int(r) for r in rows)
    sel = full[list(rows)]
    return CooperationState(Xi_a=sel[:, :p_a], Xi_h=sel[:, p_a:], full=full, rows=rows)
