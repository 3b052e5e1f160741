"""A seeded set of hard 2-player LQ games (issue 13 §5): 4 states, rank-1 state weights,
own input weights over 3 decades, strong cross-weights. Shared by the tests and
bench/design.py, so both count the same games."""
from __future__ import annotations

import numpy as np


def hard_games(n_games: int = 100, seed: int = 20261215):
    """``[(A, B, Q, R)]``: A stable-ish random (n = 4), B_1 (4×1), B_2 (4×2); Q_i = q qᵀ;
    R_ii = 10^U(−1.5, 1.5)·I; R_ij (i ≠ j) = 10^U(−1, 1)·I (strong cross-weights)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_games):
        A = rng.normal(size=(4, 4))
        A -= (np.linalg.eigvals(A).real.max() + rng.uniform(-0.5, 1.0)) * np.eye(4)
        B = [rng.normal(size=(4, 1)), rng.normal(size=(4, 2))]
        Q = []
        for _ in range(2):
            q = rng.normal(size=(4, 1))
            Q.append(q @ q.T)
        m = [1, 2]
        R = [[None, None], [None, None]]
        for i in range(2):
            for j in range(2):
                if i == j:
                    R[i][j] = 10 ** rng.uniform(-1.5, 1.5) * np.eye(m[j])
                else:
                    R[i][j] = 10 ** rng.uniform(-1.0, 1.0) * np.eye(m[j])
        out.append((A, B, Q, R))
    return out


def is_stabilising_nash(A, B, Q, R, P, K, *, tol=1e-7) -> bool:
    """An independent check of a returned equilibrium: A_c Hurwitz, each P_i the stabilising
    CARE solution of player i's best-response problem (scipy, balanced)."""
    import scipy.linalg
    Ac = A - B[0] @ K[0] - B[1] @ K[1]
    if np.linalg.eigvals(Ac).real.max() >= 0:
        return False
    for i in range(2):
        j = 1 - i
        Ai = A - B[j] @ K[j]
        Qi = Q[i] + K[j].T @ R[i][j] @ K[j]
        Pi = scipy.linalg.solve_continuous_are(Ai, B[i], (Qi + Qi.T) / 2, R[i][i])
        if np.abs(Pi - P[i]).max() > tol * max(1.0, np.abs(Pi).max()):
            return False
    return True
