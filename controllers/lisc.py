"""Step 4: the limited-information shared controller (paper: "Concept of the Limited
Information Shared Control", "Design of a LISC", eqs. extended_system_eqaution,
extended_cost_function, optim_varga_k, newMethodLinController(Integral)).

How the uncontrollable modes are handled (SPEC erratum 4)
---------------------------------------------------------
The extended state is ``x_e = [d_v, dθ, u_a, x_κ]`` (5 = n_m + p_a + k). In the design model
``ẋ_κ = Ξ_a u̇_a`` (the human's ``u̇_h`` is the other player's), so ``z = x_κ − Ξ_a u_a`` is
constant: two modes at s = 0 that no gain can move, and the CARE of the printed problem has
no stabilising solution. We change coordinates to ``[x_c, z]`` with ``x_c = [d_v, dθ, u_a]``:

* the LQR (eq. extended_cost_function) is solved on the controllable part ``x_c`` with
  ``Q_LI = diag(q)``, ``R_LI = 1`` (J is invariant to scaling, so R is fixed);
* the gain on ``z`` is a feed-forward of the human's contribution, ``K_z`` (1×2), which no
  Riccati equation determines; it is fitted, together with q, by the nested optimisation
  eq. optim_varga_k: the LISC closed loop with the human model must reproduce u_a of the FISC
  closed loop, as both run at 25 Hz, with a gain regulariser that makes the problem well
  posed (:func:`design_lisc`).

In the original coordinates ``K_LI = [K_c[0], K_c[1], K_c[2] − K_z Ξ_a, K_z]``. The mismatch is
``‖u_a^FI − u_a^LI‖`` in L2 over t ∈ [0, ∞), averaged over x0 ~ N(0, I) with u_a(0) = 0
(the same x0 distribution as J_g, SPEC erratum 9), computed exactly from a Lyapunov equation:
on the sampled loops the runtime runs (:func:`lisc_mismatch_sampled`, the design's figure)
and on the continuous ones (:func:`lisc_mismatch`, beside it).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
import scipy.optimize

from ._validation import DesignError, as_matrix, check_shape
from .model import SystemMatrices
from .riccati import lqr

__all__ = ["LISCDesign", "LISCTarget", "extended_system", "lisc_closed_loop", "lisc_mismatch",
           "lisc_mismatch_sampled", "design_lisc", "LISCController", "MEASURED_STATES",
           "LISC_STARTS", "LISC_UPDATES", "lisc_sampled", "sampled_loops", "integrator_zoh"]

#: Indices of the states LISC may measure: d_v, dθ.
MEASURED_STATES = (2, 3)


def extended_system(sys: SystemMatrices, Xi_a):
    """``(A_e, B_e)`` of eq. extended_system_eqaution, shapes (5, 5), (5, 1).

    .. math::
        \\dot x_e = \\begin{bmatrix}A_m & B_{a,m} & 0\\\\0&0&0\\\\0&0&0\\end{bmatrix} x_e
        + \\begin{bmatrix}0\\\\1\\\\Ξ_a\\end{bmatrix}\\dot u_a

    with ``x_m = [d_v, dθ]``. (A_e, B_e) is not stabilisable (SPEC erratum 4).
    """
    Xi_a = as_matrix(Xi_a, "Xi_a")
    m = list(MEASURED_STATES)
    k = Xi_a.shape[0]
    ne = len(m) + 1 + k
    A_e = np.zeros((ne, ne))
    A_e[:2, :2] = sys.A[np.ix_(m, m)]
    A_e[:2, 2:3] = sys.B_a[m]
    B_e = np.zeros((ne, 1))
    B_e[2, 0] = 1.0
    B_e[3:, :] = Xi_a
    return A_e, B_e


def _measurement_map(K_h, Xi_a, Xi_h):
    """``x_e = C [x; u_a]`` when the human plays ``u_h = −K_h x``; shape (5, 5)."""
    C = np.zeros((5, 5))
    C[0, 2] = C[1, 3] = C[2, 4] = 1.0
    C[3:, :4] = -Xi_h @ K_h
    C[3:, 4:5] = Xi_a
    return C


def lisc_closed_loop(sys: SystemMatrices, K_LI, K_h, Xi_a, Xi_h) -> np.ndarray:
    """Closed loop of LISC with a human ``u_h = −K_h x``: ``d/dt [x; u_a] = A_LI [x; u_a]``, (5, 5).

    ``x_κ = Ξ_a u_a + Ξ_h u_h`` is formed from the inputs, ``u̇_a = −K_LI x_e``.
    """
    K_LI = as_matrix(K_LI, "K_LI")
    check_shape(K_LI, (1, 5), "K_LI")
    A = np.zeros((5, 5))
    A[:4, :4] = sys.A - sys.B_h @ K_h
    A[:4, 4:5] = sys.B_a
    A[4:5, :] = -K_LI @ _measurement_map(K_h, Xi_a, Xi_h)
    return A


@dataclasses.dataclass(frozen=True)
class LISCTarget:
    """What a LISC is designed to reproduce (eq. optim_varga_k): the FISC closed loop and the
    cooperation state it is read through.

    Attributes
    ----------
    K_FI : (1, 4) ndarray, the automation's FISC gain, ``u_a = −K_FI x``
    K_h : (2, 4) ndarray, the human's Nash gain of the FI game, ``u_h = −K_h x``
    Xi_a, Xi_h : (2, 1), (2, 2) ndarrays, the cooperation state ``x_κ = Ξ_a u_a + Ξ_h u_h``
    """

    K_FI: np.ndarray
    K_h: np.ndarray
    Xi_a: np.ndarray
    Xi_h: np.ndarray

    def __post_init__(self):
        for name, shape in (("K_FI", (1, 4)), ("K_h", (2, 4)), ("Xi_a", (2, 1)),
                            ("Xi_h", (2, 2))):
            M = as_matrix(getattr(self, name), name)
            check_shape(M, shape, name)
            object.__setattr__(self, name, M)

    @classmethod
    def of(cls, fisc, coop) -> "LISCTarget":
        """From a FISC design (``.K_a``, ``.K_h``) and a cooperation state (``.Xi_a``, ``.Xi_h``)."""
        return cls(K_FI=fisc.K_a, K_h=fisc.K_h, Xi_a=coop.Xi_a, Xi_h=coop.Xi_h)


def lisc_mismatch(sys: SystemMatrices, K_LI, target: LISCTarget, *, Sigma0=None) -> tuple:
    """``(relative, absolute)`` L2 mismatch of u_a between the FISC and LISC closed loops.

    .. math::
        e(t) = u_a^{FI}(t) - u_a^{LI}(t),\\quad
        \\text{absolute}^2 = \\mathbb{E}_{x_0}\\int_0^\\infty e^2 dt,\\quad
        \\text{relative} = \\text{absolute} / \\big(\\mathbb{E}\\int (u_a^{FI})^2\\big)^{1/2}

    Both loops start at the same x0 ~ N(0, Sigma0) (default I), LISC with u_a(0) = 0.
    Returns ``(inf, inf)`` when the LISC loop is not stable.
    """
    K_FI, K_h, Xi_a, Xi_h = target.K_FI, target.K_h, target.Xi_a, target.Xi_h
    A_FI = sys.A - sys.B_a @ K_FI - sys.B_h @ K_h
    A_LI = lisc_closed_loop(sys, K_LI, K_h, Xi_a, Xi_h)
    if np.linalg.eigvals(A_LI).real.max() >= 0:
        return float("inf"), float("inf")
    Abig = scipy.linalg.block_diag(A_FI, A_LI)
    C = np.hstack([-K_FI, np.zeros((1, 4)), -np.ones((1, 1))])
    W = scipy.linalg.solve_continuous_lyapunov(Abig.T, -C.T @ C)
    S0 = np.eye(4) if Sigma0 is None else np.asarray(Sigma0, dtype=float)
    L = np.linalg.cholesky(S0 + 1e-300 * np.eye(4)) if Sigma0 is not None else np.eye(4)
    T = np.vstack([L, L, np.zeros((1, 4))])
    err2 = float(np.trace(T.T @ W @ T))
    Wfi = scipy.linalg.solve_continuous_lyapunov(A_FI.T, -K_FI.T @ K_FI)
    ref2 = float(np.trace(L.T @ Wfi @ L))
    err = np.sqrt(max(err2, 0.0))
    return err / np.sqrt(ref2), err


def integrator_zoh(k_s: float, dt: float) -> tuple:
    """LISC's integrator over one tick, exactly: ``u̇_a = −k_s u_a + r`` with ``r`` held gives
    ``u_a[k+1] = a u_a[k] + b r[k]``, ``a = e^{−k_s dt}``, ``b = (1 − a)/k_s`` (``b = dt`` as
    ``k_s → 0``). ``k_s`` in 1/s, ``dt`` in s."""
    a = float(np.exp(-k_s * dt))
    b = dt if abs(k_s * dt) < 1e-9 else (1.0 - a) / k_s
    return a, b


#: The two sampled forms of LISC's integrator u̇_a = −K_LI x_e at the loop's tick
#: (:func:`lisc_sampled`, :class:`LISCController`).
LISC_UPDATES = ("lagged", "lag-free")


def _check_update(update: str) -> str:
    if update not in LISC_UPDATES:
        raise ValueError(f"update: expected one of {LISC_UPDATES}, got {update!r}")
    return update


def lisc_sampled(disc, K_LI, Xi_a, Xi_h, dt: float, *, update: str = "lagged") -> tuple:
    """The plant with LISC as the runtime runs them at ``dt``, open in the human's input:
    ``z = [x; w]`` (5,), ``z[k+1] = M z[k] + N u_h[k]`` with ``M`` (5, 5), ``N`` (5, 2).

    ``disc`` is the ZOH of (A, B) at ``dt`` (:func:`~controllers.model.discretize`). LISC's
    integrator ``u̇_a = −k_s u_a + r`` with ``k_s = K_LI[2] + K_LI[3:]·Ξ_a`` and
    ``r = −[K_LI[0], K_LI[1]]·[d_v, dθ] − K_LI[3:]·Ξ_h·u_h`` is integrated exactly over the
    tick with r held (:func:`integrator_zoh`, ``a = e^{−k_s dt}``, ``b = (1 − a)/k_s``). The
    two sampled forms (:data:`LISC_UPDATES`) differ in which sample of r the u_a applied
    over tick k has seen:

    * ``"lagged"``: ``u_a[k+1] = a·u_a[k] + b·r[k]``; tick k applies ``u_a[k]``, formed
      from the samples up to k − 1 (one tick of lag). ``w = u_a[k]``.
    * ``"lag-free"``: ``u_a[k] = a·u_a[k−1] + b·r[k]``; tick k applies the integrator's
      value after this tick's sample of d_v, dθ and u_h (available before u_a is sent:
      the loop forms u_h first). ``w = u_a[k−1]``, the value applied last tick.
    """
    _check_update(update)
    Bda, Bdh = disc.Bd[:, :1], disc.Bd[:, 1:]
    k = np.asarray(K_LI, dtype=float).reshape(5)
    ks = float(k[2] + k[3:] @ np.asarray(Xi_a, dtype=float).reshape(2))
    a, b = integrator_zoh(ks, dt)
    kh = (k[3:] @ np.asarray(Xi_h, dtype=float)).reshape(1, 2)
    # the integrator's next value: a·w − b·k_v·[d_v, dθ] − b·k_h·u_h
    w_next = np.zeros((1, 5))
    w_next[0, 2:4] = -b * k[:2]
    w_next[0, 4] = a
    n_next = -b * kh
    M = np.zeros((5, 5))
    M[:4, :4] = disc.Ad
    if update == "lagged":       # apply w, then advance it
        M[:4, 4:5] = Bda
        N = np.vstack([Bdh, n_next])
    else:                        # advance w with this tick's samples, apply the new value
        M[:4, :] += Bda @ w_next
        N = np.vstack([Bdh + Bda @ n_next, n_next])
    M[4:5, :] = w_next
    return M, N


def sampled_loops(sys: SystemMatrices, K_LI, target: LISCTarget, dt: float, disc=None,
                   update: str = "lagged"):
    """The FISC and LISC loops as the runtime runs them at ``dt``: ``(F, M)``, (4, 4), (5, 5).

    The plant is the exact ZOH of (A, B) with every input held over the tick; the human
    plays ``u_h[k] = −K_h x[k]``; FISC applies ``u_a[k] = −K_FI x[k]``; LISC applies its
    held ``u_a[k]`` and integrates ``u̇_a = −K_LI x_e`` over the tick exactly in its own
    feedback ``k_s = K_LI[2] + K_LI[3:]·Ξ_a`` (as :class:`LISCController`):
    ``u_a[k+1] = e^{−k_s dt} u_a[k] + (1 − e^{−k_s dt})/k_s · r[k]``.
    """
    from .model import discretize
    d = disc if disc is not None else discretize(sys.A, sys.B, dt)
    M, N = lisc_sampled(d, K_LI, target.Xi_a, target.Xi_h, dt, update=update)
    M[:, :4] -= N @ target.K_h            # the human plays u_h = −K_h x
    F = d.Ad - d.Bd[:, :1] @ target.K_FI - d.Bd[:, 1:] @ target.K_h
    return F, M


def lisc_mismatch_sampled(sys: SystemMatrices, K_LI, target: LISCTarget, *,
                          dt: float = 0.04) -> tuple:
    r"""``(relative, absolute)`` mismatch of u_a between FISC and LISC as run at ``dt``.

    .. math::
        \text{absolute}^2 = \mathbb{E}_{x_0}\sum_{k \ge 0}
            \big(u_a^{FI}[k] - u_a^{LI}[k]\big)^2\,dt,\quad
        \text{relative} = \text{absolute}\big/\big(\mathbb{E}\textstyle\sum (u_a^{FI}[k])^2 dt\big)^{1/2}

    with both sampled loops of :func:`sampled_loops` from x0 ~ N(0, I), LISC from
    u_a[0] = 0 (discrete Lyapunov equations). The continuous figure is :func:`lisc_mismatch`.
    Returns ``(inf, inf)`` when the sampled LISC loop is not stable.
    """
    F, M = sampled_loops(sys, K_LI, target, dt)
    if np.abs(np.linalg.eigvals(M)).max() >= 1:
        return float("inf"), float("inf")
    return _sampled_error(F, M, target.K_FI, dt, _sampled_reference(F, target.K_FI, dt))


def _sampled_reference(F, K_FI, dt) -> float:
    W = scipy.linalg.solve_discrete_lyapunov(F.T, K_FI.T @ K_FI * dt)
    return float(np.trace(W))


def _sampled_error(F, M, K_FI, dt, ref2) -> tuple:
    big = scipy.linalg.block_diag(F, M)
    C = np.hstack([-K_FI, np.zeros((1, 4)), -np.ones((1, 1))])
    W = scipy.linalg.solve_discrete_lyapunov(big.T, C.T @ C * dt)
    T = np.vstack([np.eye(4), np.eye(4), np.zeros((1, 4))])
    err = float(np.sqrt(max(float(np.trace(T.T @ W @ T)), 0.0)))
    return err / np.sqrt(ref2), err


@dataclasses.dataclass(frozen=True)
class LISCDesign:
    """Result of :func:`design_lisc`.

    Attributes
    ----------
    K_LI : (1, 5) ndarray, ``u̇_a = −K_LI x_e``, x_e = [d_v, dθ, u_a, x_κ1, x_κ2]
    Q_LI : (3, 3) ndarray, LQR weight on the controllable part [d_v, dθ, u_a]
    R_LI : (1, 1) ndarray
    K_c : (1, 3) ndarray, the LQR gain on the controllable part
    K_z : (1, 2) ndarray, the fitted gain on z = x_κ − Ξ_a u_a
    mismatch : float, relative mismatch of u_a to FISC on the sampled loop the runtime runs
        (:func:`lisc_mismatch_sampled`, at ``dt``)
    mismatch_abs : float, the same, absolute
    mismatch_continuous : float, relative, on the continuous loops (:func:`lisc_mismatch`)
    objective : float, the minimised ``mismatch² + ρ‖K_LI‖²``
    rho : float, the gain regulariser ρ
    dt : float, the tick the design was made for (s)
    closed_loop_eigs : (5,) ndarray, continuous LISC loop with the human model
    sampled_eigs : (5,) ndarray, eigenvalues of the sampled loop, as s = log(z)/dt (1/s)
    iterations : int
    optimizer_message : str
    converged : bool, every accepted start converged (always True: otherwise DesignError)
    starts : tuple of float, the objective each start reached (a spread flags local minima)
    """

    K_LI: np.ndarray
    Q_LI: np.ndarray
    R_LI: np.ndarray
    K_c: np.ndarray
    K_z: np.ndarray
    mismatch: float
    mismatch_abs: float
    mismatch_continuous: float
    objective: float
    rho: float
    dt: float
    closed_loop_eigs: np.ndarray
    sampled_eigs: np.ndarray
    iterations: int
    optimizer_message: str
    converged: bool
    starts: tuple


def _assemble(K_c, K_z, Xi_a):
    return np.hstack([K_c[:, :2], K_c[:, 2:3] - K_z @ Xi_a, K_z])


_WALL = 30.0   # |log q| beyond this is numerically meaningless; an optimum there raises


def _objective(sys, target: LISCTarget, *, rho, dt):
    """``(objective(p), gains(p))`` of :func:`design_lisc` over p = (log q, K_z)."""
    from .model import discretize
    K_FI, Xi_a = target.K_FI, target.Xi_a
    A_e, B_e = extended_system(sys, Xi_a)
    A_c, B_c = A_e[:3, :3], B_e[:3]
    R = np.eye(1)
    disc = discretize(sys.A, sys.B, dt)   # once: the objective runs thousands of times
    F, _ = sampled_loops(sys, np.zeros((1, 5)), target, dt, disc)
    ref2 = _sampled_reference(F, K_FI, dt)

    def gains(p):
        K_c = lqr(A_c, B_c, np.diag(np.exp(p[:3])), R).K
        return K_c, p[3:5].reshape(1, 2)

    def objective(p):
        if np.any(np.abs(p[:3]) > _WALL):
            return 1e6
        try:
            K_c, K_z = gains(p)
        except DesignError:
            return 1e6
        K_LI = _assemble(K_c, K_z, Xi_a)
        _, M = sampled_loops(sys, K_LI, target, dt, disc)
        if np.abs(np.linalg.eigvals(M)).max() >= 1:
            return 1e6
        rel, _ = _sampled_error(F, M, K_FI, dt, ref2)
        return rel * rel + rho * float((K_LI * K_LI).sum())
    return objective, gains


#: Starts of the nested optimisation, in (log q, K_z); the best converged one is kept.
LISC_STARTS = ((0.0, 0.0, 0.0, 0.0, 0.0), (2.0, 4.0, 2.0, 0.0, 0.0))


def design_lisc(sys: SystemMatrices, target: LISCTarget, *, rho: float = 1e-4,
                dt: float = 0.04, starts=LISC_STARTS, maxiter: int = 2000) -> LISCDesign:
    r"""Design K_LI by eq. optim_varga_k on the controllable part (module docstring): the
    LISC that reproduces ``target`` (the FISC loop, :meth:`LISCTarget.of`).

    .. math::
        \min_{q, K_z}\ m_s(K_{LI})^2 + ρ\,\lVert K_{LI}\rVert_F^2\quad\text{s.t.}\quad
        K_c = \mathrm{LQR}\big(A_c, B_c, \operatorname{diag}(q), 1\big),\
        K_{LI} = [K_c[0], K_c[1], K_c[2] - K_z Ξ_a, K_z]

    ``m_s`` is the relative u_a mismatch to FISC on the sampled loops the runtime runs at
    ``dt`` (:func:`lisc_mismatch_sampled`). Without the regulariser the problem is not
    well posed: LISC starts at u_a(0) = 0 while FISC jumps to −K_FI x0, so the mismatch
    falls towards an infinitely fast loop and the optimum runs off to infinite gains (with
    bounds it sits on whichever bound is chosen). ``ρ = 1e-4`` prices a gain of 10 like a
    mismatch of 0.1. BFGS over ``(log q, K_z)`` (central-difference gradients, gradient
    tolerance 1e-9) from each of ``starts``; a start that does not converge is not used, the
    best converged one is kept, and every start's objective is reported (a spread flags a
    local minimum).

    Raises
    ------
    DesignError : no start converged to a stable sampled LISC loop
    """
    if not (rho > 0 and np.isfinite(rho)):
        raise ValueError(f"rho: expected a positive number, got {rho}")
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt: expected a positive number, got {dt}")
    Xi_a, Xi_h, K_h = target.Xi_a, target.Xi_h, target.K_h
    objective, gains = _objective(sys, target, rho=rho, dt=dt)
    wall = _WALL
    R = np.eye(1)
    # BFGS on central-difference gradients: the objective is smooth, and the gradient to
    # ~1e-10 pins the optimum far tighter than a simplex's function values can (the
    # landscape is flat along K_z: Nelder–Mead left 1e-5 between runs).
    opts = {"maxiter": maxiter, "gtol": 1e-9, "finite_diff_rel_step": 1e-5}
    results = [scipy.optimize.minimize(objective, np.asarray(p0, dtype=float), method="BFGS",
                                       jac="3-point", options=opts) for p0 in starts]
    ok = [r for r in results if r.success and r.fun < 1e3]
    if not ok:
        raise DesignError("LISC: the nested optimisation did not converge from any start ("
                          + "; ".join(f"{r.message} at objective {r.fun:.4g}" for r in results)
                          + ")")
    best = min(ok, key=lambda r: r.fun)
    if np.any(np.abs(best.x[:3]) > wall - 1):
        raise DesignError(f"LISC: the optimum sits at the |log q| ≤ {wall:g} wall "
                          f"(log q = {np.round(best.x[:3], 2).tolist()})")
    K_c, K_z = gains(best.x)
    K_LI = _assemble(K_c, K_z, Xi_a)
    rel, ab = lisc_mismatch_sampled(sys, K_LI, target, dt=dt)
    rel_c, _ = lisc_mismatch(sys, K_LI, target)
    eigs = np.linalg.eigvals(lisc_closed_loop(sys, K_LI, K_h, Xi_a, Xi_h))
    _, M = sampled_loops(sys, K_LI, target, dt)
    s_eigs = np.log(np.linalg.eigvals(M).astype(complex)) / dt
    return LISCDesign(K_LI=K_LI, Q_LI=np.diag(np.exp(best.x[:3])), R_LI=R, K_c=K_c, K_z=K_z,
                      mismatch=rel, mismatch_abs=ab, mismatch_continuous=rel_c,
                      objective=float(best.fun), rho=float(rho), dt=float(dt),
                      closed_loop_eigs=eigs, sampled_eigs=s_eigs,
                      iterations=int(sum(r.nit for r in results)),
                      optimizer_message=str(best.message), converged=True,
                      starts=tuple(float(r.fun) for r in results))


class LISCController:
    """Runtime LISC (eqs. newMethodLinController, newMethodLinControllerIntegral).

    Each call of :meth:`step` forms ``x_κ = Ξ_a u_a + Ξ_h u_h`` from its own u_a and the
    measured human inputs, ``x_e = [d_v, dθ, u_a, x_κ]``, advances the integral
    ``u_a = ∫ u̇_a``, ``u̇_a = −K_LI x_e``, and returns the u_a to apply over the coming tick.
    It starts at ``u_a(0) = 0``. It only ever sees d_v, dθ and u_h: the manipulator states
    are not part of its interface.

    The integral is taken exactly over the tick with the measurements held: u_a feeds back
    on itself through ``k_s = K_LI[2] + K_LI[3:]·Ξ_a`` (about 20 s⁻¹ for the mismatch design
    and the published one), so ``u_a ← e^{−k_s dt} u_a + (1 − e^{−k_s dt})/k_s · r`` with r the
    rest of ``u̇_a``. Forward Euler at 25 Hz would put k_s·dt ≈ 0.8 and miss the continuous
    loop by more than 40 %. ``update`` is the sampled form (:func:`lisc_sampled`, the one the
    design and the virtual subjects' internal model use): ``"lagged"`` returns the value
    before this tick's sample and then advances, ``"lag-free"`` advances with this tick's
    sample and returns the new value.
    """

    def __init__(self, K_LI, Xi_a, Xi_h, *, update: str = "lagged"):
        self.K = as_matrix(K_LI, "K_LI").reshape(1, 5)
        self.Xi_a = as_matrix(Xi_a, "Xi_a").reshape(2, 1)
        self.Xi_h = as_matrix(Xi_h, "Xi_h").reshape(2, 2)
        self.update = _check_update(update)
        self._lag_free = update == "lag-free"
        k = self.K[0]
        self._k = tuple(float(v) for v in k)
        self._k_self = float(k[2] + k[3] * self.Xi_a[0, 0] + k[4] * self.Xi_a[1, 0])
        # K_κ·Ξ_h: the gain from u_h to u̇_a.
        self._k_h = tuple(float(v) for v in (k[3:5] @ self.Xi_h))
        self._cache_dt = None
        self.u_a = 0.0

    def reset(self) -> None:
        self.u_a = 0.0

    def _coeffs(self, dt):
        if dt != self._cache_dt:
            self._cache_dt = dt
            self._a, self._b = integrator_zoh(self._k_self, dt)
        return self._a, self._b

    def step(self, measured, u_h, dt: float) -> float:
        """Return u_a for this tick and advance the integrator.

        Parameters
        ----------
        measured : (2,) array_like, ``[d_v, dθ]`` in m, rad
        u_h : (2,) array_like, the human's ``[ȧ, α̇]`` in m/s, rad/s
        dt : float, the tick in s
        """
        k0, k1 = self._k[0], self._k[1]
        kh0, kh1 = self._k_h
        r = -(k0 * float(measured[0]) + k1 * float(measured[1])
              + kh0 * float(u_h[0]) + kh1 * float(u_h[1]))
        a, b = self._coeffs(dt)
        ua = self.u_a
        self.u_a = a * ua + b * r
        return self.u_a if self._lag_free else ua
