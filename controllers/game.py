"""The shared-control game of the vehicle-manipulator: the human model, the global cost
J_g and the closed loop of a gain stack (paper: "Ground Truth Human Model", eq.
glob_cost_w_param; SPEC erratum 9)."""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from ._validation import DesignError, as_matrix
from .model import SystemMatrices
from .nash import NashResult, feedback_nash

__all__ = ["HumanModel", "PAPER_HUMAN", "GlobalCost", "PAPER_GLOBAL_COST", "global_cost",
           "vm_game_nash", "published_fi_nash", "automation_weights", "join_R_a", "split_R_a"]


@dataclasses.dataclass(frozen=True)
class HumanModel:
    """Ground-truth human cost (paper: Q_h = diag(4.5, 1, 0.5, 0.5), R_h = diag(0, 1.05, 0.9)).

    ``R_h = diag(0, 1.05, 0.9)`` means the human does not weigh u_a (R_ha = 0) and weighs
    their own inputs with R_hh = diag(1.05, 0.9) (SPEC erratum 2).
    """

    Q: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([4.5, 1.0, 0.5, 0.5]))
    R_hh: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([1.05, 0.9]))
    R_ha: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((1, 1)))


PAPER_HUMAN = HumanModel()


@dataclasses.dataclass(frozen=True)
class GlobalCost:
    """Weights of eq. glob_cost_w_param, ``J_g = ½∫ xᵀQ_g x + uᵀR_g u dt`` with u = [u_a, u_h]."""

    Q: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([5.5, 0.5, 1.25, 0.85]))
    R: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([1.0, 1.45, 1.35]))


PAPER_GLOBAL_COST = GlobalCost()


def automation_weights(theta):
    """Split the FISC parameter vector θ (7,) into ``(Q_a, R_aa, R_ah)``.

    θ = [q_1, q_2, q_3, q_4, r_aa, r_ah1, r_ah2]: Q_a = diag(q), R_aa = r_aa,
    R_ah = diag(r_ah1, r_ah2) (the paper's R_a = diag(r_aa, r_ah1, r_ah2)).
    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (7,):
        raise ValueError(f"theta: expected shape (7,) but found {theta.shape}")
    return np.diag(theta[:4]), np.array([[theta[4]]]), np.diag(theta[5:7])


def vm_game_nash(sys: SystemMatrices, Q_a, R_aa, R_ah, human: HumanModel = PAPER_HUMAN, *,
                 K0=None) -> NashResult:
    """Feedback Nash of the automation (player 0) and the human (player 1)."""
    R = [[R_aa, R_ah], [human.R_ha, human.R_hh]]
    return feedback_nash(sys.A, [sys.B_a, sys.B_h], [Q_a, human.Q], R, K0=K0)


def join_R_a(R_aa, R_ah) -> np.ndarray:
    """(3, 3) ``blkdiag(R_aa, R_ah)``: the automation's input weights in the paper's layout
    (:func:`split_R_a` splits it again)."""
    R_a = np.zeros((3, 3))
    R_a[:1, :1] = R_aa
    R_a[1:, 1:] = R_ah
    return R_a


def split_R_a(R_a) -> tuple:
    """``(R_aa (1, 1), R_ah (2, 2))`` of a (3, 3) ``blkdiag(R_aa, R_ah)`` (e.g.
    ``PUBLISHED.R_a_FI``); the inverse of :func:`join_R_a`."""
    R_a = np.asarray(R_a, dtype=float)
    return R_a[:1, :1], R_a[1:, 1:]


def published_fi_nash(sys: SystemMatrices, human: HumanModel = PAPER_HUMAN, *,
                      K0=None) -> NashResult:
    """The feedback Nash equilibrium of the paper's printed FI game: the automation's
    ``Q_a_FI`` and ``R_a_FI`` (:data:`~controllers.published.PUBLISHED`) against ``human``."""
    from .published import PUBLISHED
    return vm_game_nash(sys, PUBLISHED.Q_a_FI, *split_R_a(PUBLISHED.R_a_FI), human, K0=K0)


def global_cost(A_cl, K, cost: GlobalCost = PAPER_GLOBAL_COST, *, x0=None, tau=None) -> float:
    """The global cost J_g of a closed loop ``ẋ = A_cl x, u = −K x`` (eq. glob_cost_w_param).

    The paper gives neither x0 nor τ (SPEC erratum 9). Default: infinite horizon averaged
    over ``x0 ~ N(0, I)``:

    .. math::
        J_g = \\tfrac12 \\operatorname{tr} P_g,\\qquad
        A_c^T P_g + P_g A_c + Q_g + K^T R_g K = 0 .

    With ``x0`` (n,) given: ``½ x0ᵀ P_g x0``; with ``tau`` too, the finite horizon
    ``½ x0ᵀ (P_g − e^{A_cᵀτ} P_g e^{A_cτ}) x0``.

    Parameters
    ----------
    A_cl : (n, n) array_like, Hurwitz
    K : (m, n) array_like, stacked gains ``[K_a; K_h]``
    cost : GlobalCost
    x0 : (n,) array_like, optional
    tau : float, optional (needs x0)
    """
    A_cl = as_matrix(A_cl, "A_cl")
    K = as_matrix(K, "K")
    if np.linalg.eigvals(A_cl).real.max() >= 0:
        raise DesignError("global cost: the closed loop is not stable")
    W = cost.Q + K.T @ cost.R @ K
    Pg = scipy.linalg.solve_continuous_lyapunov(A_cl.T, -W)
    Pg = (Pg + Pg.T) / 2
    if x0 is None:
        if tau is not None:
            raise ValueError("tau: a finite horizon needs x0")
        return 0.5 * float(np.trace(Pg))
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if tau is None:
        return 0.5 * float(x0 @ Pg @ x0)
    if not (tau > 0):
        raise ValueError(f"tau: expected > 0, got {tau}")
    E = scipy.linalg.expm(A_cl * tau)
    return 0.5 * float(x0 @ (Pg - E.T @ Pg @ E) @ x0)
