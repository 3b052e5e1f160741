"""Feedback Nash equilibria of infinite-horizon linear-quadratic differential games.

The paper's coupled Riccati equations (eq. sol_i_Ric) are misprinted; we solve the correct
feedback-Nash conditions (Engwerda 2005, ch. 8; SPEC erratum 2).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import numpy as np
import scipy.linalg

from .riccati import care_residual
from ._validation import DesignError, as_matrix, check_shape, check_square, check_symmetric

__all__ = ["NashResult", "feedback_nash", "coupled_residual", "best_response_gain",
           "evaluate_policy"]


@dataclasses.dataclass(frozen=True)
class NashResult:
    """A verified feedback Nash equilibrium.

    Attributes
    ----------
    K : list of (m_i, n) ndarray
        Gains, ``u_i = -K_i x``.
    P : list of (n, n) ndarray
        Value matrices, ``J_i = ½ x0ᵀ P_i x0``.
    A_cl : (n, n) ndarray
        ``A − Σ B_i K_i``.
    iterations : int
        Best-response sweeps plus Newton iterations used.
    residual : float
        Relative coupled residual (max over players).
    start : str
        Which start the equilibrium came from: ``"K0"`` (the caller's warm start) or
        ``"lqr"`` (the default start: the LQR of the team problem).
    method : str
        ``"best-response"``, ``"best-response+newton"`` or ``"newton"``.
    """

    K: list
    P: list
    A_cl: np.ndarray
    iterations: int
    residual: float
    start: str
    method: str

    @property
    def closed_loop_eigs(self) -> np.ndarray:
        return np.linalg.eigvals(self.A_cl)


def _validate(A, B, Q, R):
    A = as_matrix(A, "A")
    n = check_square(A, "A")
    if not isinstance(B, (list, tuple)) or not isinstance(Q, (list, tuple)):
        raise ValueError("B, Q: expected one matrix per player (lists)")
    N = len(B)
    if N < 1 or len(Q) != N:
        raise ValueError(f"Q: expected {N} matrices (one per player) but found {len(Q)}")
    Bs = []
    for i, Bi in enumerate(B):
        Bi = as_matrix(Bi, f"B[{i}]")
        if Bi.shape[0] != n:
            raise ValueError(f"B[{i}]: expected {n} rows but found shape {Bi.shape}")
        Bs.append(Bi)
    Qs = []
    for i, Qi in enumerate(Q):
        Qi = check_symmetric(as_matrix(Qi, f"Q[{i}]"), f"Q[{i}]")
        check_shape(Qi, (n, n), f"Q[{i}]")
        Qs.append(Qi)
    if not isinstance(R, (list, tuple)) or len(R) != N or any(
            not isinstance(r, (list, tuple)) or len(r) != N for r in R):
        raise ValueError(f"R: expected an {N}x{N} nested list, R[i][j] = player i's weight on u_j")
    Rs = []
    for i in range(N):
        row = []
        for j in range(N):
            mj = Bs[j].shape[1]
            Rij = check_symmetric(as_matrix(R[i][j], f"R[{i}][{j}]"), f"R[{i}][{j}]")
            check_shape(Rij, (mj, mj), f"R[{i}][{j}]")
            row.append(Rij)
        if np.linalg.eigvalsh(row[i]).min() <= 0:
            raise ValueError(f"R[{i}][{i}]: expected a positive definite matrix")
        Rs.append(row)
    return A, Bs, Qs, Rs


def _gains(B, R, P):
    return [np.linalg.solve(R[i][i], B[i].T @ P[i]) for i in range(len(B))]


def _acl(A, B, K):
    return A - sum(B[i] @ K[i] for i in range(len(B)))


def _stage_weight(Q, R, K, i, *, but=None):
    """Player i's state weight under the gains ``K``: ``Q_i + Σ_j K_jᵀ R_ij K_j`` (over
    ``j ≠ but`` when given)."""
    return Q[i] + sum(K[j].T @ R[i][j] @ K[j] for j in range(len(K)) if j != but)


def _coupled_terms(A, B, Q, R, P):
    """The terms of each player's coupled Riccati equation (below), with ``K`` and ``A_c``."""
    K = _gains(B, R, P)
    Ac = _acl(A, B, K)
    terms = [[Ac.T @ P[i], P[i] @ Ac, Q[i]] + [K[j].T @ R[i][j] @ K[j] for j in range(len(B))]
             for i in range(len(B))]
    return terms, K, Ac


def coupled_residual(A, B, Q, R, P) -> float:
    """Relative residual of the coupled Riccati equations (SPEC erratum 2).

    .. math::
        0 = A_c^T P_i + P_i A_c + Q_i + \\sum_j K_j^T R_{ij} K_j,\\quad
        K_j = R_{jj}^{-1} B_j^T P_j,\\quad A_c = A - \\sum_j B_j K_j

    Returns the max over players of ``‖res_i‖_F`` divided by the sum of the Frobenius norms
    of the terms.
    """
    worst = 0.0
    for terms in _coupled_terms(A, B, Q, R, P)[0]:
        scale = sum(np.linalg.norm(t) for t in terms)
        worst = max(worst, float(np.linalg.norm(sum(terms)) / max(scale, np.finfo(float).tiny)))
    return worst


def best_response_gain(A, B, Q, R, K, i, *, balanced: bool = True):
    """Player i's best response to the others' gains ``K`` (CARE of the reduced problem).

    Returns ``(K_i, P_i)``; raises DesignError if that CARE has no stabilising solution.
    scipy can return a non-stabilising or inaccurate P silently (P ≈ 4e8 with residual 1 was
    seen), so the result is checked: finite, ``A_i − B_i K_i`` Hurwitz, relative CARE
    residual below 1e-6. ``balanced=False`` skips scipy's balancing (faster).
    """
    try:
        return _best_response(A, B, Q, R, K, i, balanced=balanced, check=True)
    except DesignError:
        if not balanced:
            raise
        # scipy's balancing can wreck an ill-posed pair (a player whose B_i is 0: the CARE
        # is then a Lyapunov equation; the balanced solve had residual > 1e-6 where the
        # plain one is exact, found by test_property_random_games). The same equation,
        # solved without it, is checked the same way.
        return _best_response(A, B, Q, R, K, i, balanced=False, check=True)


def _best_response(A, B, Q, R, K, i, *, balanced: bool, check: bool):
    """:func:`best_response_gain`; ``check=False`` for the intermediate sweeps of
    :func:`feedback_nash`, whose result the acceptance test verifies as a whole."""
    N = len(B)
    Ai = A - sum(B[j] @ K[j] for j in range(N) if j != i)
    Qi = _stage_weight(Q, R, K, i, but=i)
    try:
        Pi = scipy.linalg.solve_continuous_are(Ai, B[i], (Qi + Qi.T) / 2, R[i][i],
                                               balanced=balanced)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"player {i}'s best response has no stabilising solution") from exc
    Pi = (Pi + Pi.T) / 2
    Ki = np.linalg.solve(R[i][i], B[i].T @ Pi)
    if not check:
        return Ki, Pi
    if not np.all(np.isfinite(Pi)) or np.linalg.eigvals(Ai - B[i] @ Ki).real.max() >= 0:
        raise DesignError(f"player {i}'s best response: the CARE solution is not stabilising")
    if care_residual(Ai, B[i], (Qi + Qi.T) / 2, R[i][i], Pi) > 1e-6:
        raise DesignError(f"player {i}'s best response: the CARE solution is inaccurate")
    return Ki, Pi


def evaluate_policy(A, B, Q, R, K):
    """Costs-to-go of fixed gains: ``A_cᵀP_i + P_iA_c + Q_i + Σ_j K_jᵀR_ijK_j = 0``.

    Raises DesignError if ``A_c`` is not Hurwitz (the costs are then infinite).
    """
    Ac = _acl(A, B, K)
    if np.linalg.eigvals(Ac).real.max() >= 0:
        raise DesignError("the gains do not stabilise the closed loop")
    P = []
    for i in range(len(B)):
        Pi = scipy.linalg.solve_continuous_lyapunov(Ac.T, -_stage_weight(Q, R, K, i))
        P.append((Pi + Pi.T) / 2)
    return P


@functools.cache
def _triu(n: int):
    # Newton packs and unpacks every iterate: the indices were 10 % of a hard game's time
    return np.triu_indices(n)


def _pack(P):
    iu = _triu(P[0].shape[0])
    return np.concatenate([Pi[iu] for Pi in P])


def _unpack(z, N, n):
    iu = _triu(n)
    k = len(iu[0])
    out = []
    for i in range(N):
        M = np.zeros((n, n))
        M[iu] = z[i * k:(i + 1) * k]
        out.append(M + np.triu(M, 1).T)
    return out


def _coupled_F(A, B, Q, R, P):
    """The coupled Riccati equations' left-hand sides ``F_i(P)``, with ``K`` and ``A_c``."""
    terms, K, Ac = _coupled_terms(A, B, Q, R, P)
    # in this order: Newton's iterates (and FISC's optimum after them) are kept bit for bit
    return [t[0] + t[1] + t[2] + sum(t[3:]) for t in terms], K, Ac


def _newton(A, B, Q, R, P0, *, max_iter):
    """Newton's method on the coupled equations with the analytic Jacobian.

    The directional derivative along ``dP_k`` (with ``dK_k = R_kk⁻¹B_kᵀdP_k``) is
    ``dF_i = −(B_k dK_k)ᵀP_i − P_i B_k dK_k + dK_kᵀR_ik K_k + K_kᵀR_ik dK_k``
    ``+ [i = k](A_cᵀdP_i + dP_i A_c)``; the unknowns are the upper triangles of the P_i.
    Returns ``(P, iterations)``; the caller checks the result.
    """
    N, n = len(B), A.shape[0]
    iu = np.triu_indices(n)
    nt = len(iu[0])
    basis = []
    for a, b in zip(*iu):
        E = np.zeros((n, n))
        E[a, b] = E[b, a] = 1.0
        basis.append(E)
    E = np.stack(basis)  # (nt, n, n): all directions at once
    RinvB = [np.linalg.solve(R[k][k], B[k].T) for k in range(N)]
    P = [Pi.copy() for Pi in P0]
    it = 0
    for it in range(1, max_iter + 1):
        F, K, Ac = _coupled_F(A, B, Q, R, P)
        f = np.concatenate([Fi[iu] for Fi in F])
        if not np.all(np.isfinite(f)):
            break
        J = np.empty((N * nt, N * nt))
        for k in range(N):
            dK = RinvB[k] @ E                     # (nt, m_k, n)
            BdK = B[k] @ dK                       # (nt, n, n)
            BdKT = np.swapaxes(BdK, 1, 2)
            dKT = np.swapaxes(dK, 1, 2)
            for i in range(N):
                RK = R[i][k] @ K[k]
                dF = -BdKT @ P[i] - P[i] @ BdK + dKT @ RK + np.swapaxes(dKT @ RK, 1, 2)
                if i == k:
                    dF = dF + Ac.T @ E + E @ Ac
                J[i * nt:(i + 1) * nt, k * nt:(k + 1) * nt] = dF[:, iu[0], iu[1]].T
        try:
            dz = np.linalg.solve(J, -f)
        except np.linalg.LinAlgError:
            break
        z = _pack(P) + dz
        P = _unpack(z, N, n)
        if np.abs(dz).max() <= 1e-13 * max(1.0, np.abs(z).max()):
            break
    return P, it


def feedback_nash(A, B: Sequence, Q: Sequence, R: Sequence, *, K0: Sequence | None = None,
                  max_sweeps: int = 200, tol: float = 1e-9, margin: float = 1e-6,
                  restarts: int = 20, seed: int = 0) -> NashResult:
    """Feedback Nash equilibrium of an N-player infinite-horizon LQ game.

    Player i minimises :math:`J_i = \\tfrac12\\int_0^\\infty x^T Q_i x + \\sum_j u_j^T R_{ij} u_j\\,dt`
    subject to :math:`\\dot x = A x + \\sum_j B_j u_j`. The equilibrium satisfies (SPEC
    erratum 2, correcting the paper's eq. sol_i_Ric)

    .. math::
        0 = A_c^T P_i + P_i A_c + Q_i + \\sum_j K_j^T R_{ij} K_j,\\quad
        K_i = R_{ii}^{-1} B_i^T P_i,\\quad A_c = A - \\sum_j B_j K_j .

    Algorithm: from a stabilising start (``K0`` if given, else the LQR of the team problem
    ``Q = ΣQ_i, R = blkdiag(R_ii)``), Gauss-Seidel best-response CARE sweeps until the
    coupled residual is small, then Newton's method (analytic Jacobian) if needed. With ``K0`` given the polish is tried first from
    the policy evaluation of ``K0``, so a warm start selects the equilibrium nearest to it
    (equilibria need not be unique). A cold start (no ``K0``) that fails is tried again as
    a warm start from the team LQR (Newton from its policy evaluation first), then from
    ``restarts`` random stabilising gains (LQR gains of random weights drawn from
    ``default_rng(seed)``, so the result is reproducible). Every candidate passes the same
    acceptance (A_c Hurwitz with the margin, coupled residual below ``tol``): a
    non-stabilising root is never returned.

    Parameters
    ----------
    A : (n, n) array_like
    B : list of (n, m_i) array_like
    Q : list of (n, n) array_like
    R : nested list, ``R[i][j]`` of shape (m_j, m_j): player i's weight on u_j
    K0 : list of (m_i, n) array_like, optional, keyword-only
        Warm start; must stabilise ``A − Σ B_i K0_i``.
    tol : float
        Required relative coupled residual (default 1e-9).
    margin : float
        Required stability margin, ``max Re λ(A_cl) < −margin``.

    Returns
    -------
    NashResult

    Raises
    ------
    ValueError
        Malformed arguments.
    DesignError
        No stabilising equilibrium was found from the start, or the candidate failed a
        check (residual, stability margin, best-response consistency).

    References
    ----------
    J. Engwerda, *LQ Dynamic Optimization and Differential Games*, Wiley 2005, ch. 8.

    Examples
    --------
    One player: the equilibrium is the LQR.

    >>> r = feedback_nash([[1.0]], [[[1.0]]], [[[1.0]]], [[[[1.0]]]])
    >>> round(float(r.P[0][0, 0]), 10), r.residual < 1e-9
    (2.4142135624, True)
    """
    opts = {"max_sweeps": max_sweeps, "tol": tol, "margin": margin}
    try:
        return _feedback_nash_from(A, B, Q, R, K0=K0, **opts)
    except DesignError as first:
        if K0 is not None or restarts < 0:
            raise
        cold_error = first
    A, B, Q, R = _validate(A, B, Q, R)
    N, n = len(B), A.shape[0]
    Bt = np.hstack(B)
    splits = np.cumsum([Bi.shape[1] for Bi in B])[:-1]

    def split(Kt):
        return list(np.split(Kt, splits, axis=0))
    Rt = scipy.linalg.block_diag(*[R[i][i] for i in range(N)])
    try:
        Pt = scipy.linalg.solve_continuous_are(A, Bt, sum(Q) + 1e-9 * np.eye(n), Rt)
    except (np.linalg.LinAlgError, ValueError):
        raise cold_error from None   # not stabilisable at all: no start can help
    starts = [("lqr-eval", split(np.linalg.solve(Rt, Bt.T @ Pt)))]
    rng = np.random.default_rng(seed)
    for k in range(restarts):
        W = rng.normal(size=(n, n))
        Rs = np.diag(10.0 ** rng.uniform(-2, 2, Bt.shape[1]))
        try:
            Ps = scipy.linalg.solve_continuous_are(A, Bt, W @ W.T + 1e-3 * np.eye(n), Rs)
        except (np.linalg.LinAlgError, ValueError):
            continue
        starts.append((f"restart {k + 1}", split(np.linalg.solve(Rs, Bt.T @ Ps))))
    for name, K in starts:
        try:
            res = _feedback_nash_from(A, B, Q, R, K0=K, **opts)
            # The fallbacks reach the hard games, where P can be badly scaled: each P_i is
            # also confirmed as its player's stabilising best response (balanced CARE).
            for i in range(N):
                _, Pbr = best_response_gain(A, B, Q, R, res.K, i)
                if np.linalg.norm(Pbr - res.P[i]) > 1e-6 * max(1.0, np.linalg.norm(res.P[i])):
                    raise DesignError(f"player {i}'s P is not its best response")
        except DesignError:
            continue
        return dataclasses.replace(res, start=name)
    raise DesignError(f"{cold_error}; also tried the team LQR's policy evaluation and "
                      f"{restarts} random stabilising starts")


#: Gauss-Seidel sweeps without a 0.1 % better residual after which they stop (see below).
_STALL_SWEEPS = 20


def _feedback_nash_from(A, B, Q, R, *, K0, max_sweeps, tol, margin) -> NashResult:
    """One attempt of :func:`feedback_nash` from ``K0`` (None: the team LQR)."""
    A, B, Q, R = _validate(A, B, Q, R)
    N, n = len(B), A.shape[0]
    iterations = 0
    P_warm = None  # the Newton solution from K0, tried before the sweeps

    if K0 is not None:
        if len(K0) != N:
            raise ValueError(f"K0: expected {N} gains but found {len(K0)}")
        K = []
        for i, Ki in enumerate(K0):
            Ki = as_matrix(Ki, f"K0[{i}]")
            check_shape(Ki, (B[i].shape[1], n), f"K0[{i}]")
            K.append(Ki)
        start = "K0"
        try:
            P_eval = evaluate_policy(A, B, Q, R, K)
        except DesignError as exc:
            raise DesignError("K0 does not stabilise the closed loop") from exc
        P_warm, it = _newton(A, B, Q, R, P_eval, max_iter=50)
        iterations += it
    else:
        start = "lqr"
        Bt = np.hstack(B)
        Rt = scipy.linalg.block_diag(*[R[i][i] for i in range(N)])
        try:
            Pt = scipy.linalg.solve_continuous_are(A, Bt, sum(Q) + 1e-9 * np.eye(n), Rt)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise DesignError("the game is not stabilisable: the team LQR has no "
                              "stabilising solution") from exc
        Kt = np.linalg.solve(Rt, Bt.T @ Pt)
        splits = np.cumsum([Bi.shape[1] for Bi in B])[:-1]
        K = [k for k in np.split(Kt, splits, axis=0)]

    def accept(P):
        if not all(np.all(np.isfinite(Pi)) for Pi in P):
            return None
        Kc = _gains(B, R, P)
        Ac = _acl(A, B, Kc)
        if np.linalg.eigvals(Ac).real.max() >= -margin:
            return None
        # With the coupled equations solved, each P_i solves player i's reduced CARE, whose
        # closed loop A_i − B_i K_i is A_c: A_c Hurwitz makes P_i that CARE's stabilising
        # solution, so re-solving the CAREs (26 % of a solve) is not needed. What remains is
        # to make sure the equations really are solved, also for a badly scaled P (a
        # relative residual of 4e-10 was seen on P ≈ 1e9 that was no equilibrium): each P_i
        # must be the closed loop's own cost-to-go, one small Lyapunov solve per player.
        if coupled_residual(A, B, Q, R, P) >= tol:
            return None
        try:
            P_eval = evaluate_policy(A, B, Q, R, Kc)
        except DesignError:
            return None
        for Pe, Pi in zip(P_eval, P):
            if np.linalg.norm(Pe - Pi) > 1e-6 * max(1.0, np.linalg.norm(Pi)):
                return None
        return Kc, Ac

    if P_warm is not None:
        ok = accept(P_warm)
        if ok is not None:
            return NashResult(K=ok[0], P=P_warm, A_cl=ok[1], iterations=iterations,
                              residual=coupled_residual(A, B, Q, R, P_warm), start=start,
                              method="newton")

    # Gauss-Seidel best-response sweeps, stopped once the coupled residual is well below tol.
    P = [None] * N
    converged = False
    best, since_best = math.inf, 0
    for sweep in range(max_sweeps):
        iterations += 1
        try:
            for i in range(N):
                K[i], P[i] = _best_response(A, B, Q, R, K, i, balanced=False, check=False)
        except DesignError:
            break
        res = coupled_residual(A, B, Q, R, P)
        if res < tol * 1e-2:
            converged = True
            break
        if res < 1e-2:  # close enough for Newton's quadratic convergence
            break
        # Sweeps that cycle or drift (the hard games' unsolved starts) made no progress in
        # their last _STALL_SWEEPS: Newton from here decides, as after max_sweeps.
        if res < best * (1 - 1e-3):
            best, since_best = res, 0
        else:
            since_best += 1
            if since_best >= _STALL_SWEEPS:
                break
    if any(Pi is None for Pi in P):
        raise DesignError(f"no stabilising feedback Nash equilibrium found from the {start} "
                          "start: a best response has no stabilising solution")
    tried = [P]
    if not converged:
        # The sweeps may cycle or drift; a Newton polish from the last iterate decides.
        P_pol, it = _newton(A, B, Q, R, P, max_iter=50)
        iterations += it
        tried.insert(0, P_pol)
    for Pc in tried:
        ok = accept(Pc)
        if ok is not None:
            return NashResult(K=ok[0], P=Pc, A_cl=ok[1], iterations=iterations,
                              residual=coupled_residual(A, B, Q, R, Pc), start=start,
                              method="best-response" + ("" if converged else "+newton"))
    raise DesignError(
        f"no stabilising feedback Nash equilibrium found from the {start} start "
        f"(best-response sweeps {'converged' if converged else 'did not converge'}, "
        f"residual {min(coupled_residual(A, B, Q, R, Pc) for Pc in tried):.3g})")
