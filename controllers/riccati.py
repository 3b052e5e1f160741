"""Continuous-time algebraic Riccati equation and LQR, through scipy.

A thin layer over :func:`scipy.linalg.solve_continuous_are` that validates the arguments,
turns scipy's failures into :class:`DesignError`, and checks the result is stabilising.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from ._validation import DesignError, as_matrix, check_shape, check_square, check_symmetric

__all__ = ["LQRResult", "lqr", "care_residual"]


@dataclasses.dataclass(frozen=True)
class LQRResult:
    """Result of :func:`lqr`.

    Attributes
    ----------
    K : (m, n) ndarray
        Gain, ``u = -K x``.
    P : (n, n) ndarray
        Stabilising solution of the CARE (symmetric).
    closed_loop_eigs : (n,) ndarray
        Eigenvalues of ``A - B K``.
    residual : float
        Relative residual of the CARE.
    """

    K: np.ndarray
    P: np.ndarray
    closed_loop_eigs: np.ndarray
    residual: float


def care_residual(A, B, Q, R, P) -> float:
    """Relative residual ``‖AᵀP + PA − PBR⁻¹BᵀP + Q‖_F / (‖AᵀP‖_F·2 + ‖Q‖_F + ‖PBR⁻¹BᵀP‖_F)``."""
    G = P @ B @ np.linalg.solve(R, B.T @ P)
    res = A.T @ P + P @ A - G + Q
    scale = 2 * np.linalg.norm(A.T @ P) + np.linalg.norm(Q) + np.linalg.norm(G)
    return float(np.linalg.norm(res) / max(scale, np.finfo(float).tiny))


def lqr(A, B, Q, R, *, margin: float = 1e-9) -> LQRResult:
    """Infinite-horizon LQR by the stabilising CARE solution.

    .. math::
        0 = A^T P + P A - P B R^{-1} B^T P + Q,\\qquad K = R^{-1} B^T P

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    Q : (n, n) array_like, symmetric positive semi-definite
    R : (m, m) array_like, symmetric positive definite
    margin : float, keyword-only
        The closed loop must satisfy ``max Re λ(A − BK) < −margin``.

    Raises
    ------
    ValueError
        Wrong shapes, non-finite or asymmetric weights, R not positive definite.
    DesignError
        No stabilising solution (e.g. (A, B) not stabilisable).

    Examples
    --------
    Scalar integrator: ``P = sqrt(Q R)``.

    >>> res = lqr([[0.0]], [[1.0]], [[4.0]], [[1.0]])
    >>> round(float(res.P[0, 0]), 12), res.residual < 1e-12
    (2.0, True)
    """
    A = as_matrix(A, "A")
    n = check_square(A, "A")
    B = as_matrix(B, "B")
    if B.shape[0] != n:
        raise ValueError(f"B: expected {n} rows but found shape {B.shape}")
    m = B.shape[1]
    Q = check_symmetric(as_matrix(Q, "Q"), "Q")
    check_shape(Q, (n, n), "Q")
    R = check_symmetric(as_matrix(R, "R"), "R")
    check_shape(R, (m, m), "R")
    if np.linalg.eigvalsh(R).min() <= 0:
        raise ValueError("R: expected a positive definite matrix")
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"CARE has no stabilising solution: {exc}") from exc
    P = (P + P.T) / 2
    K = np.linalg.solve(R, B.T @ P)
    eigs = np.linalg.eigvals(A - B @ K)
    if not np.all(np.isfinite(P)) or eigs.real.max() >= -margin:
        raise DesignError(
            f"CARE solution is not stabilising (max Re λ = {eigs.real.max():.3g})")
    return LQRResult(K=K, P=P, closed_loop_eigs=eigs, residual=care_residual(A, B, Q, R, P))
