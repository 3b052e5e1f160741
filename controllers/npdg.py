"""Step 2: near potential differential games (paper: "Near Potential Differential Games",
"Method for Finding a LQ NPDG").

Analysis of a game against a potential game (differential distance eq. diff_distance, the
LQ-NPDG lemma bound, the CSME def. SDD, ε(Δ) eq. end_of_proof) and the identification of a
potential function from measured trajectories by the inverse-LQR LMI eq.
optim_find_pot_games (cvxpy + Clarabel).
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import Sequence

import numpy as np
import scipy.linalg

from ._validation import DesignError, as_matrix
from .riccati import lqr

__all__ = ["NPDGResult", "estimate_gains", "identify_npdg", "differential_distance",
           "lemma_bound", "csme", "epsilon_bound", "closed_loop_trajectory"]


def closed_loop_trajectory(A_cl, x0, t) -> np.ndarray:
    """``x(t) = e^{A_cl t} x0`` (eq. sol_NE / sol_pot) at the times ``t`` (T,), shape (T, n).

    Uses the exact step ``e^{A_cl Δt}`` for uniformly spaced ``t``.
    """
    A_cl = as_matrix(A_cl, "A_cl")
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    t = np.asarray(t, dtype=float).reshape(-1)
    X = np.empty((len(t), len(x0)))
    if len(t) == 0:
        return X
    dts = np.diff(t)
    X[0] = scipy.linalg.expm(A_cl * t[0]) @ x0
    if len(dts) and np.allclose(dts, dts[0], rtol=1e-9, atol=1e-12):
        Phi = scipy.linalg.expm(A_cl * dts[0])
        for k in range(1, len(t)):
            X[k] = Phi @ X[k - 1]
    else:
        for k in range(1, len(t)):
            X[k] = scipy.linalg.expm(A_cl * t[k]) @ x0
    return X


def estimate_gains(X, U) -> np.ndarray:
    """Least-squares feedback gain ``K̂`` from samples of ``u = −K x``.

    Parameters
    ----------
    X : (T, n) array_like, measured states
    U : (T, m) array_like, measured inputs ``[u_a, u_h]`` stacked

    Returns
    -------
    K_hat : (m, n) ndarray, minimising ``‖U + X K̂ᵀ‖_F``.
    """
    X = as_matrix(X, "X")
    U = as_matrix(U, "U")
    if X.shape[0] != U.shape[0]:
        raise ValueError(f"U: expected {X.shape[0]} samples but found {U.shape[0]}")
    if X.shape[0] < X.shape[1]:
        raise ValueError("X: fewer samples than states, the gain is not identifiable")
    sol, *_ = np.linalg.lstsq(X, -U, rcond=None)
    return sol.T


@dataclasses.dataclass(frozen=True)
class NPDGResult:
    """Result of :func:`identify_npdg`.

    Attributes
    ----------
    Q_p : (n, n) ndarray
    R_p : (m, m) ndarray
    P_p : (n, n) ndarray, the LMI's P (cost-to-go of K̂ under (Q_p, R_p))
    beta : float, the bound β of ``I ⪯ blkdiag(Q_p, R_p) ⪯ βI``
    delta : float, the smallest Δ of the grid for which the LMI was feasible
    deltas_tried : tuple of float
    K_p : (m, n) ndarray, gain of the CARE re-solved with (Q_p, R_p) (the verification)
    P_care : (n, n) ndarray, that CARE's solution
    gain_error : float, ``max |K_p − K̂|``
    lemma_bound : float, ``max_i ‖B_iᵀ(P_care − P_i)‖₂ · x_max`` (constraint (e), checked)
    constraint_f : tuple of float, ``‖R_p⁻¹‖₂‖R_ii‖₂`` per player (constraint (f), checked)
    constraint_f_ok : bool, all of them ≥ 1
    exact : bool, whether (c) was imposed as an equality
    solver_status : str, cvxpy's status of the kept solution ("optimal", or
        "optimal_inaccurate (re-checked)" when the numpy re-check passed)
    solver_warnings : tuple of str, what the solver warned during the kept solve
    """

    Q_p: np.ndarray
    R_p: np.ndarray
    P_p: np.ndarray
    beta: float
    delta: float
    deltas_tried: tuple
    K_p: np.ndarray
    P_care: np.ndarray
    gain_error: float
    lemma_bound: float
    constraint_f: tuple
    constraint_f_ok: bool
    exact: bool
    solver_status: str
    solver_warnings: tuple = ()


class _LMI:
    """The LMI of eq. optim_find_pot_games for one K̂, built once with Δ as a cvxpy
    parameter: re-solving it for another Δ skips cvxpy's compilation, which was 91 % of a
    solve (the noise study solves it ~8 times per K̂)."""

    def __init__(self, A, Bs, K_hat, P_players, x_max, exact, cp):
        n = A.shape[0]
        B = np.hstack(Bs)
        m = B.shape[1]
        sizes = [Bi.shape[1] for Bi in Bs]
        offs = np.concatenate([[0], np.cumsum(sizes)])
        P = cp.Variable((n, n), symmetric=True)
        Q = cp.Variable((n, n), symmetric=True)
        R = cp.Variable((m, m), symmetric=True)
        beta = cp.Variable()
        rho = cp.Variable(nonneg=True)
        self.delta = delta = cp.Parameter(nonneg=True)
        Ac = A - B @ K_hat
        # (b) in policy-evaluation form; equal to the printed (b) whenever (c) holds, and
        # symmetric, so it stays consistent for a noisy K̂.
        cons = [Ac.T @ P + P @ Ac + Q + K_hat.T @ R @ K_hat == 0]
        if exact:
            cons.append(B.T @ P - R @ K_hat == 0)  # (c)
        M = cp.bmat([[Q, np.zeros((n, m))], [np.zeros((m, n)), R]])
        cons += [M >> np.eye(n + m), M << beta * np.eye(n + m)]  # (d)
        for i, Bi in enumerate(Bs):
            rows = slice(offs[i], offs[i + 1])
            # (e) as printed: max_i ‖B_iᵀP_p − B_iᵀP_i‖₂ x_max ≤ Δ
            cons.append(cp.sigma_max(Bi.T @ P - Bi.T @ P_players[i]) * x_max <= delta)
            if not exact:
                # (c) relaxed to the differential distance to the measured players:
                # ‖∂H_p/∂u_i‖ = ‖(B_iᵀP_p − R_p[i,:]K̂) x‖ ≤ Δ along the trajectories.
                cons.append(cp.sigma_max(Bi.T @ P - R[rows, :] @ K_hat) * x_max <= rho)
        if exact:
            objective = beta  # β, not β² (SPEC erratum 6)
        else:
            # The stationarity residual first (it is the differential distance), β second.
            cons.append(rho <= delta)
            objective = rho + 1e-3 * beta
        self.prob = cp.Problem(cp.Minimize(objective), cons)
        self._vars = (P, Q, R, beta)
        self._check = (Ac, B, K_hat, exact)
        self._cp = cp

    def solve(self, delta: float):
        """``(solution, status, solver warnings)`` at Δ = ``delta``; the solution is None
        unless the solver found it and the numpy re-check passed."""
        cp, prob = self._cp, self.prob
        self.delta.value = delta
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                prob.solve(solver=cp.CLARABEL)
            except cp.error.SolverError as exc:
                return None, f"solver error: {exc}", _texts(caught)
        said = _texts(caught)
        if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return None, prob.status, said
        P, Q, R, beta = self._vars
        sol = (P.value, Q.value, R.value, float(beta.value))
        # Every solution is re-checked in numpy; an "inaccurate" one is kept only if it
        # passes (treating it as infeasible would move on to a larger Δ than needed).
        Ac, B, K_hat, exact = self._check
        bad = _lmi_violation(Ac, B, K_hat, *sol, exact=exact)
        if bad is not None:
            return None, f"{prob.status}, rejected by the re-check: {bad}", said
        status = prob.status if prob.status == cp.OPTIMAL else f"{prob.status} (re-checked)"
        return sol, status, said


def _texts(caught) -> tuple:
    return tuple(f"{w.category.__name__}: {w.message}" for w in caught)


def _lmi_violation(Ac, B, K_hat, P, Q, R, beta, *, exact: bool, tol: float = 1e-6):
    """None if the solution meets (b), (c) (if exact) and (d) to ``tol`` (relative for the
    equalities, absolute on the eigenvalues of (d)); else what it violates."""
    n, m = Q.shape[0], R.shape[0]
    Qs, Rs, Ps = (Q + Q.T) / 2, (R + R.T) / 2, (P + P.T) / 2
    scale = max(1.0, float(np.abs(Qs).max()), float(np.abs(Ps).max()))
    res_b = Ac.T @ Ps + Ps @ Ac + Qs + K_hat.T @ Rs @ K_hat
    if np.abs(res_b).max() > tol * scale * 10:
        return f"(b) residual {np.abs(res_b).max():.2e}"
    if exact:
        res_c = B.T @ Ps - Rs @ K_hat
        if np.abs(res_c).max() > tol * scale * 10:
            return f"(c) residual {np.abs(res_c).max():.2e}"
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[n:, n:] = Qs, Rs
    lo, hi = np.linalg.eigvalsh(M)[[0, -1]]
    if lo < 1 - tol * 10:
        return f"(d) λ_min(blkdiag(Q, R)) = {lo:.6g} < 1"
    if hi > beta * (1 + tol * 10):
        return f"(d) λ_max(blkdiag(Q, R)) = {hi:.6g} > β = {beta:.6g}"
    return None


def identify_npdg(A, B: Sequence, K_hat, P_players: Sequence, R_own: Sequence, *, x_max: float,
                  exact: bool = True, delta_grid: Sequence[float] | None = None,
                  search: str = "first") -> NPDGResult:
    """Identify a (near) potential game for the measured gain stack K̂ (eq. optim_find_pot_games).

    .. math::
        \\min_{Q_p, R_p, P_p, β}\\ β\\quad\\text{s.t.}\\quad
        (A - BK̂)^T P_p + P_p (A - BK̂) + Q_p + K̂^T R_p K̂ = 0,\\ \\
        B^T P_p = R_p K̂,\\ \\
        I ⪯ \\operatorname{blkdiag}(Q_p, R_p) ⪯ βI,\\ \\
        \\max_i \\lVert B_i^T P_p - B_i^T P_i\\rVert_2\\, x_{max} ≤ Δ .

    Deviations from the printed problem, all on purpose (SPEC erratum 6):

    * (b) is written in its policy-evaluation form, which equals the printed
      ``AᵀP + PA + Q − PBK̂ = 0`` whenever (c) holds and is symmetric by construction.
    * With ``exact=False`` (noisy K̂, for which no exact potential exists) (c) becomes the
      bound on the differential distance ``ρ = max_i ‖B_iᵀP_p − R_p[i,:]K̂‖₂ x_max ≤ Δ``,
      and the objective is ``ρ + 10⁻³β`` (the distance first, the conditioning second).
    * The non-convex (f) ``‖R_p⁻¹‖‖R_ii‖ ≥ 1`` is dropped from the solve and checked after.
    * β is minimised instead of β² (same minimiser, linear objective).

    Δ runs over ``delta_grid`` (default 0.05, 0.10, …, 5.0) and the first feasible value is
    kept (the paper: "Δ is iteratively chosen"); ``search="smallest"`` bisects the grid for
    its smallest feasible Δ instead (feasibility is monotone in Δ; a Δ whose verification
    fails counts as infeasible), as the noise study does. The LMI is built once and
    re-solved for each Δ. Every solution is verified by re-solving the CARE with (Q_p, R_p)
    and comparing its gain with K̂.

    Parameters
    ----------
    A : (n, n) array_like
    B : list of (n, m_i) array_like
    K_hat : (Σm_i, n) array_like, the estimated stacked gain
    P_players : list of (n, n) array_like, the players' Riccati solutions of the game
    R_own : list of (m_i, m_i) array_like, the players' own input weights R_ii (for (f))
    x_max : float, keyword-only, the largest state norm over the trajectories
    exact : bool, keyword-only
    delta_grid : sequence of float, keyword-only
    search : ``"first"`` (default) or ``"smallest"``, keyword-only

    Raises
    ------
    DesignError
        Infeasible for every Δ tried (the message lists them), or the verifying CARE fails
        (``"first"``); infeasible at the grid's largest Δ (``"smallest"``).
    """
    import cvxpy as cp  # imported here: cvxpy is slow to import and only this step needs it

    A = as_matrix(A, "A")
    Bs = [as_matrix(Bi, f"B[{i}]") for i, Bi in enumerate(B)]
    Bst = np.hstack(Bs)
    K_hat = as_matrix(K_hat, "K_hat")
    if K_hat.shape != (Bst.shape[1], A.shape[0]):
        raise ValueError(f"K_hat: expected shape {(Bst.shape[1], A.shape[0])} "
                         f"but found {K_hat.shape}")
    Ps = [as_matrix(Pi, f"P_players[{i}]") for i, Pi in enumerate(P_players)]
    if not (x_max > 0):
        raise ValueError(f"x_max: expected > 0, got {x_max}")
    grid = list(delta_grid) if delta_grid is not None else [round(0.05 * k, 10)
                                                             for k in range(1, 101)]
    if search not in ("first", "smallest"):
        raise ValueError(f"search: expected 'first' or 'smallest', got {search!r}")
    lmi = _LMI(A, Bs, K_hat, Ps, x_max, exact, cp)
    tried: list = []

    def at(delta):
        """The verified result at Δ = ``delta``; DesignError if the LMI or the CARE fails."""
        tried.append(float(delta))
        sol, status, said = lmi.solve(float(delta))
        if sol is None:
            raise _Infeasible(status)
        return _verified(A, Bs, Bst, K_hat, Ps, R_own, x_max, exact, sol, status, said,
                         float(delta), tuple(tried))

    if search == "smallest":
        # Bisection, feasibility being monotone in Δ: the largest Δ first, then halves.
        lo, hi = 0, len(grid) - 1
        try:
            best = at(grid[hi])
        except DesignError as exc:
            raise DesignError(f"NPDG LMI infeasible at the grid's largest Δ = {grid[hi]:g}: "
                              f"{exc}") from None
        while lo < hi:      # best is always the result at grid[hi]
            mid = (lo + hi) // 2
            try:
                best, hi = at(grid[mid]), mid
            except DesignError:
                lo = mid + 1
        return dataclasses.replace(best, deltas_tried=tuple(tried))
    status = "not run"
    for delta in grid:
        try:
            return at(delta)
        except _Infeasible as exc:
            status = str(exc)
    raise DesignError(f"NPDG LMI infeasible ({status}) for every Δ tried: "
                      f"{tried[0]:g} … {tried[-1]:g} ({len(tried)} values)")


class _Infeasible(DesignError):
    """The LMI has no (re-checked) solution at this Δ."""


def _verified(A, Bs, Bst, K_hat, Ps, R_own, x_max, exact, sol, status, said, delta,
              tried) -> NPDGResult:
    """The NPDG of an LMI solution, verified: the potential function's own optimal gain
    must give back K̂ (DesignError if its CARE fails)."""
    P, Q, R, beta = sol
    Q = (Q + Q.T) / 2
    R = (R + R.T) / 2
    try:
        care = lqr(A, Bst, Q, R)
    except DesignError as exc:
        raise DesignError(f"NPDG: the identified (Q_p, R_p) give no stabilising CARE: {exc}")
    f_vals = tuple(float(np.linalg.norm(np.linalg.inv(R), 2) * np.linalg.norm(Ri, 2))
                   for Ri in R_own)
    bound = max(float(np.linalg.norm(Bi.T @ care.P - Bi.T @ Pi, 2)) for Bi, Pi in zip(Bs, Ps))
    return NPDGResult(Q_p=Q, R_p=R, P_p=(P + P.T) / 2, beta=beta, delta=delta,
                      deltas_tried=tried, K_p=care.K, P_care=care.P,
                      gain_error=float(np.abs(care.K - K_hat).max()),
                      lemma_bound=bound * x_max, constraint_f=f_vals,
                      constraint_f_ok=all(v >= 1 - 1e-9 for v in f_vals), exact=exact,
                      solver_status=status, solver_warnings=said)


def differential_distance(X, U, B: Sequence, P_players: Sequence, R_own: Sequence, P_p, R_p):
    """The differential distance σ_i(t) (eq. diff_distance) along sampled trajectories.

    .. math::
        σ_i(t) = \\left\\lVert \\frac{∂H_p}{∂u_i} - \\frac{∂H_i}{∂u_i}\\right\\rVert_2
        = \\lVert (R_p u)_i + B_i^T P_p x - R_{ii} u_i - B_i^T P_i x \\rVert_2

    Parameters
    ----------
    X : (T, n), U : (T, Σm_i) stacked inputs
    B, P_players, R_own : per player
    P_p, R_p : the potential function's Riccati solution and input weight

    Returns
    -------
    sigma : (T, N) ndarray
    """
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    sizes = [np.asarray(Bi).shape[1] for Bi in B]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    RU = U @ np.asarray(R_p).T
    out = np.empty((X.shape[0], len(B)))
    for i, (Bi, Pi, Ri) in enumerate(zip(B, P_players, R_own)):
        sl = slice(offs[i], offs[i + 1])
        d = RU[:, sl] + X @ (np.asarray(P_p) @ Bi) - U[:, sl] @ np.asarray(Ri).T - X @ (Pi @ Bi)
        out[:, i] = np.linalg.norm(d, axis=1)
    return out


def lemma_bound(B: Sequence, P_players: Sequence, P_p, x_max: float) -> float:
    """LQ-NPDG lemma: ``max_i ‖B_iᵀP_p − B_iᵀP_i‖₂ · x_max``; the game is an NPDG for any Δ above it."""
    return max(float(np.linalg.norm(np.asarray(Bi).T @ (np.asarray(P_p) - Pi), 2))
               for Bi, Pi in zip(B, P_players)) * float(x_max)


def csme(A_cl_game, A_cl_potential) -> float:
    """Closed-loop system matrix error ``ΔE = ‖A*_c − A^p_c‖₂`` (def. SDD)."""
    return float(np.linalg.norm(np.asarray(A_cl_game) - np.asarray(A_cl_potential), 2))


def epsilon_bound(A_cl_potential, B, x0, delta: float, t) -> np.ndarray:
    """ε(Δ, t) of eq. end_of_proof: ``‖e^{A^p_c t} x0‖₂ · (e^{2‖B‖₂Δt} − 1)`` at times t (T,)."""
    t = np.asarray(t, dtype=float).reshape(-1)
    Xp = closed_loop_trajectory(A_cl_potential, x0, t)
    nb = float(np.linalg.norm(np.asarray(B), 2))
    return np.linalg.norm(Xp, axis=1) * np.expm1(2 * nb * float(delta) * t)
