"""The NPDG identification under measurement noise (paper: Table res_traj_noise)."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ._validation import DesignError
from .model import SystemMatrices
from .npdg import (closed_loop_trajectory, differential_distance, estimate_gains,
                   identify_npdg)

__all__ = ["NoiseStudyConfig", "NoiseRow", "noise_study", "add_noise"]


@dataclasses.dataclass(frozen=True)
class NoiseStudyConfig:
    """Choices the paper does not state (printed beside the table).

    x0s : initial states [d_m, dα, d_v, dθ] of the identification runs: one run per state,
        0.1 (m or rad) in that state alone, so the least-squares gain sees every direction
        (a single run from one x0 leaves K̂ ill-conditioned: max error 1.2 at 20 dB).
    horizon : s per run; dt : sampling in s (25 Hz, as the test bench).
    SNR (dB) is per measured channel (each state and each input):
    ``σ²_noise = mean(signal²) / 10^(SNR/10)``, white Gaussian, independent per channel.
    """

    x0s: tuple = ((0.1, 0.0, 0.0, 0.0), (0.0, 0.1, 0.0, 0.0), (0.0, 0.0, 0.1, 0.0),
                  (0.0, 0.0, 0.0, 0.1))
    horizon: float = 10.0
    dt: float = 0.04
    snr_db: tuple = (5.0, 10.0, 20.0, 30.0)
    seeds: int = 20
    delta_step: float = 0.05
    delta_max: float = 5.0


@dataclasses.dataclass(frozen=True)
class NoiseRow:
    """One SNR level: mean and sd over seeds of the table's three columns."""

    snr_db: float
    max_sigma_mean: float
    max_sigma_sd: float
    max_dx_mean: float
    max_dx_sd: float
    delta_mean: float
    delta_sd: float
    n_ok: int
    n_failed: int


def add_noise(S, snr_db: float, rng: np.random.Generator) -> np.ndarray:
    """``S + ϱ`` with white Gaussian ϱ per column at ``SNR = 10 log10(P_signal / P_noise)``."""
    S = np.asarray(S, dtype=float)
    p_sig = np.mean(S ** 2, axis=0)
    sd = np.sqrt(p_sig / 10 ** (snr_db / 10))
    return S + rng.standard_normal(S.shape) * sd


def noise_study(sys: SystemMatrices, K_players: Sequence, P_players: Sequence,
                R_own: Sequence, *, config: NoiseStudyConfig = NoiseStudyConfig(),
                rng: np.random.Generator) -> list:
    """Table res_traj_noise: for each SNR, identify an NPDG from noisy trajectories.

    For each seed: the noise-free closed-loop trajectories of the game from each x0 are
    sampled at dt over the horizon and stacked; noise at the SNR is added to x and u; K̂ is the least-squares gain;
    the relaxed LMI (``identify_npdg(exact=False)``) is solved for the smallest feasible Δ on
    the grid (bisection); then, on the noise-free trajectory,

    * ``max σ_d``: ``max_{t,i} σ_i(t)`` (eq. diff_distance) with the identified (P_p, R_p);
    * ``max ‖x_p − x‖``: the potential game's closed loop (CARE gain of (Q_p, R_p)) from the
      same x0s against the game's;
    * ``Δ``: the smallest feasible Δ.

    Returns a list of :class:`NoiseRow`, one per SNR.
    """
    B = [sys.B_a, sys.B_h]
    Bst = sys.B
    K = np.vstack(K_players)
    A_cl = sys.A - Bst @ K
    t = np.arange(0.0, config.horizon + 1e-12, config.dt)
    X = np.vstack([closed_loop_trajectory(A_cl, x0, t) for x0 in config.x0s])
    U = -X @ K.T
    x_max = float(np.linalg.norm(X, axis=1).max())
    grid = [round(config.delta_step * k, 10)
            for k in range(1, int(round(config.delta_max / config.delta_step)) + 1)]
    rows = []
    for snr in config.snr_db:
        sig, dx, dl = [], [], []
        failed = 0
        for _ in range(config.seeds):
            Xn = add_noise(X, snr, rng)
            Un = add_noise(U, snr, rng)
            K_hat = estimate_gains(Xn, Un)
            xm = max(x_max, float(np.linalg.norm(Xn, axis=1).max()))
            try:
                res = identify_npdg(sys.A, B, K_hat, P_players, R_own, x_max=xm, exact=False,
                                    delta_grid=grid, search="smallest")
            except DesignError:
                failed += 1
                continue
            delta = res.delta
            s = differential_distance(X, U, B, P_players, R_own, res.P_care, res.R_p)
            Xp = np.vstack([closed_loop_trajectory(sys.A - Bst @ res.K_p, x0, t)
                            for x0 in config.x0s])
            sig.append(float(s.max()))
            dx.append(float(np.linalg.norm(Xp - X, axis=1).max()))
            dl.append(float(delta))

        def ms(v):
            return (float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0) \
                if v else (float("nan"), float("nan"))
        rows.append(NoiseRow(float(snr), *ms(sig), *ms(dx), *ms(dl), n_ok=len(sig),
                             n_failed=failed))
    return rows
