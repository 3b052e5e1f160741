"""Step 1: the full-information shared controller (FISC) by the bilevel problem eq.
optim_flad (Flad et al. 2014): the outer SQP tunes the automation's cost θ, the inner level
is the feedback Nash equilibrium with the human model, the outer objective is J_g."""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize

from ._validation import DesignError
from .game import (GlobalCost, HumanModel, PAPER_GLOBAL_COST, PAPER_HUMAN, automation_weights,
                   global_cost, join_R_a, split_R_a, vm_game_nash)
from .model import SystemMatrices

__all__ = ["FISCDesign", "design_fisc", "THETA0", "THETA_BOUNDS"]

#: The paper's initial value θ0 = [5, 0.1, 1, 0.9, 0.1, 0, 0].
THETA0 = np.array([5.0, 0.1, 1.0, 0.9, 0.1, 0.0, 0.0])
#: Bounds: Q_a ⪰ 0, R_aa > 0, R_ah ⪰ 0 (our choice; the paper gives none).
THETA_BOUNDS = [(0.0, 50.0)] * 4 + [(1e-2, 50.0)] + [(0.0, 50.0)] * 2


@dataclasses.dataclass(frozen=True)
class FISCDesign:
    """Result of :func:`design_fisc`.

    Attributes
    ----------
    theta : (7,) ndarray
    Q_a : (4, 4) ndarray
    R_a : (3, 3) ndarray, ``blkdiag(R_aa, R_ah)`` (the paper's layout)
    K_a : (1, 4) ndarray, the FISC gain, ``u_a = −K_a x``
    K_h : (2, 4) ndarray, the human model's Nash gain
    P_a, P_h : (4, 4) ndarray
    J_g : float, the global cost at the optimum
    J_g0 : float, the global cost at θ0
    iterations : int, SQP iterations
    nash_solves : int, inner Nash solves
    equilibrium_jumps : int
        Inner solves whose gain moved by more than 25 % relative to the warm start: the
        inner solution may have moved to another equilibrium branch.
    sqp_message : str
    """

    theta: np.ndarray
    Q_a: np.ndarray
    R_a: np.ndarray
    K_a: np.ndarray
    K_h: np.ndarray
    P_a: np.ndarray
    P_h: np.ndarray
    J_g: float
    J_g0: float
    iterations: int
    nash_solves: int
    equilibrium_jumps: int
    sqp_message: str

    @property
    def R_aa(self) -> np.ndarray:
        """(1, 1): the automation's weight on its own input."""
        return split_R_a(self.R_a)[0]

    @property
    def R_ah(self) -> np.ndarray:
        """(2, 2): the automation's weight on the human's input."""
        return split_R_a(self.R_a)[1]


class _InnerNash:
    """The inner level of eq. optim_flad along the SQP: each Nash solve warm-started from
    the last accepted gains (so the SQP follows one branch of equilibria), with the count of
    solves, of jumps between branches, and the best point evaluated."""

    def __init__(self, sys, human, cost):
        self.sys, self.human, self.cost = sys, human, cost
        self.K = None            # the warm start: the last accepted gains
        self.solves = 0
        self.jumps = 0           # solves whose gain moved > 25 % from the warm start
        self.best_J, self.best_K = np.inf, None

    def solve(self, theta):
        Q_a, R_aa, R_ah = automation_weights(theta)
        self.solves += 1
        res = vm_game_nash(self.sys, Q_a, R_aa, R_ah, self.human, K0=self.K)
        if self.K is not None:
            prev, new = np.vstack(self.K), np.vstack(res.K)
            if np.abs(new - prev).max() > 0.25 * max(np.abs(prev).max(), 1e-12):
                self.jumps += 1
        self.K = res.K
        return res

    def objective(self, theta) -> float:
        """J_g at θ for the SQP; 1e6 (a wall) where the game has no stabilising equilibrium."""
        try:
            res = self.solve(theta)
        except DesignError:
            saved, self.K = self.K, None
            try:  # the warm start may be poor after a large step: try the default start
                res = self.solve(theta)
            except DesignError:
                self.K = saved
                return 1e6
        J = global_cost(res.A_cl, np.vstack(res.K), self.cost)
        if J < self.best_J:
            self.best_J, self.best_K = J, res.K
        return J


def design_fisc(sys: SystemMatrices, *, human: HumanModel = PAPER_HUMAN,
                cost: GlobalCost = PAPER_GLOBAL_COST, theta0=THETA0, bounds=THETA_BOUNDS,
                maxiter: int = 200, ftol: float = 1e-10) -> FISCDesign:
    """Solve the bilevel FISC design eq. optim_flad.

    .. math::
        θ^* = \\arg\\min_θ J_g\\big(K_a(θ), K_h(θ)\\big)\\quad\\text{s.t. }
        (K_a, K_h)\\text{ is the feedback Nash equilibrium of } (J_a(θ), J_h)

    SLSQP (scipy) with finite-difference gradients; every inner Nash solve is warm-started
    from the last accepted one, so the SQP follows one branch of equilibria, and jumps
    between branches are counted. J_g is the infinite-horizon cost averaged over
    x0 ~ N(0, I) (SPEC erratum 9). J_g is invariant to scaling θ, so the SQP may stop at any
    point on a ray; the gain is what matters.

    Raises
    ------
    DesignError
        The Nash game at θ0 has no stabilising equilibrium, or SLSQP did not converge.
    """
    theta0 = np.asarray(theta0, dtype=float)
    inner = _InnerNash(sys, human, cost)
    try:
        nash0 = inner.solve(theta0)
    except DesignError as exc:
        raise DesignError(f"FISC: no stabilising Nash equilibrium at θ0: {exc}") from exc
    J0 = global_cost(nash0.A_cl, np.vstack(nash0.K), cost)
    opt = scipy.optimize.minimize(inner.objective, theta0, method="SLSQP", bounds=bounds,
                                  options={"maxiter": maxiter, "ftol": ftol})
    if not opt.success:
        raise DesignError(f"FISC: SLSQP did not converge: {opt.message}")
    # Finish on the branch the SQP followed (equilibria need not be unique: a cold start
    # could land on another one): warm-started from the best point it evaluated.
    inner.K = inner.best_K
    final = inner.solve(opt.x)
    J_final = global_cost(final.A_cl, np.vstack(final.K), cost)
    if abs(J_final - opt.fun) > 1e-6 * max(1.0, abs(opt.fun)):
        raise DesignError(f"FISC: the final Nash solve left the SQP's equilibrium branch "
                          f"(J_g {J_final:.6g} against the SQP's {opt.fun:.6g})")
    Q_a, R_aa, R_ah = automation_weights(opt.x)
    return FISCDesign(theta=opt.x, Q_a=Q_a, R_a=join_R_a(R_aa, R_ah), K_a=final.K[0],
                      K_h=final.K[1], P_a=final.P[0], P_h=final.P[1],
                      J_g=global_cost(final.A_cl, np.vstack(final.K), cost), J_g0=J0,
                      iterations=int(opt.nit), nash_solves=inner.solves,
                      equilibrium_jumps=inner.jumps, sqp_message=str(opt.message))
