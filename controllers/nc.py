"""The non-cooperative (NC) vehicle controller (paper: "Non-cooperative controller (NC)")."""
from __future__ import annotations

import numpy as np

from .model import VMParams, PAPER_PARAMS
from .riccati import LQRResult, lqr

__all__ = ["NC_Q", "NC_R", "vehicle_subsystem", "design_nc"]

#: Weights that give the printed K_NC = [1.1, 3.2] (SPEC erratum 7).
NC_Q = np.diag([1.21, 8.04])
NC_R = np.eye(1)


def vehicle_subsystem(params: VMParams = PAPER_PARAMS):
    """``(A_v, B_v)`` of ``ḋ_v = v·dθ, ḋθ = v·δ``; shapes (2, 2), (2, 1)."""
    v = params.v
    return np.array([[0.0, v], [0.0, 0.0]]), np.array([[0.0], [v]])


def design_nc(params: VMParams = PAPER_PARAMS, *, Q=NC_Q, R=NC_R) -> LQRResult:
    """LQR of the vehicle subsystem; ``u_a = −K_NC·[d_v, dθ]``.

    With Q = diag(1.21, 8.04), R = 1 the gain is [1.1, 3.2] for every v > 0 (SPEC erratum 7).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(design_nc().K, 6).tolist()
    [[1.1, 3.2]]
    """
    A_v, B_v = vehicle_subsystem(params)
    return lqr(A_v, B_v, Q, R)
