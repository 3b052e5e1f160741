"""Every number the paper prints that lisc checks against (paper sections named per field)."""
from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Published", "PUBLISHED"]


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class Published:
    # "Identification of the NPDG with noisy measurements"
    Q_p: np.ndarray = dataclasses.field(default_factory=lambda: _ro(
        [[3.97, 0.00, 0.40, 0.31], [0.00, 1.17, 0.00, 0.00], [0.40, 0.00, 1.12, 0.05],
         [0.31, 0.00, 0.05, 0.38]]))
    R_p: np.ndarray = dataclasses.field(default_factory=lambda: _ro(
        [[1.06, 0.12, 0.09], [0.12, 1.11, 0.01], [0.09, 0.01, 0.97]]))
    P_p: np.ndarray = dataclasses.field(default_factory=lambda: _ro(
        [[0.988, -0.173, -0.439, -1.266], [-0.173, 0.530, 0.119, 0.428],
         [-0.439, 0.119, 1.767, 1.790], [-1.266, 0.428, 1.790, 4.303]]))
    delta: float = 0.05
    # Table res_traj_noise: SNR dB -> (max σ_d, max ‖x_p − x‖, Δ)
    noise_table: tuple = ((5, 0.1365, 0.0761, 0.15), (10, 0.1164, 0.0642, 0.15),
                          (20, 0.0326, 0.0198, 0.10), (30, 0.0010, 0.0123, 0.05))
    # "Design of FISC"
    Q_a_FI: np.ndarray = dataclasses.field(default_factory=lambda: _ro(
        np.diag([4.21, 3.37, 1.32, 0.35])))
    R_a_FI: np.ndarray = dataclasses.field(default_factory=lambda: _ro(np.diag([1.0, 0.0, 0.0])))
    # "Controller Setup"
    K_NC: np.ndarray = dataclasses.field(default_factory=lambda: _ro([[1.1, 3.2]]))
    K_FI: np.ndarray = dataclasses.field(default_factory=lambda: _ro([[1.02, -0.06, 0.65, 1.31]]))
    Xi_h: np.ndarray = dataclasses.field(default_factory=lambda: _ro([[0.144, 0.192],
                                                                      [0.055, 0.454]]))
    Xi_a: np.ndarray = dataclasses.field(default_factory=lambda: _ro([[0.470], [-0.127]]))
    K_LI: np.ndarray = dataclasses.field(default_factory=lambda: _ro(
        [[11.11, 25.32, 30.50, -29.01, -22.31]]))
    # "Results and Discussion" (RMSE in m; questionnaire 0..10): mean, sd per NC, FI, LI
    rmse: tuple = ((0.502, 0.264), (0.327, 0.216), (0.349, 0.219))
    q1: tuple = ((4.94, 2.21), (7.50, 1.10), (6.75, 1.39))
    q2: tuple = ((4.00, 2.10), (7.81, 1.42), (7.21, 1.47))
    q3: tuple = ((3.50, 2.28), (7.81, 1.47), (7.00, 1.41))
    n_subjects: int = 16
    p_H1: float = 7.1e-3
    p_H2: tuple = (0.15, 0.43)


PUBLISHED = Published()
