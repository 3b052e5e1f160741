"""The vehicle-manipulator error model in the Frenet frame (paper: "Model of the
vehicle-manipulator"; SPEC §1 with erratum 1).

States ``x = [d_m, dα, d_v, dθ]`` (m, rad, m, rad), automation input ``u_a = δ`` (rad),
human inputs ``u_h = [ȧ, α̇]`` (m/s, rad/s).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.linalg

__all__ = ["VMParams", "PAPER_PARAMS", "system_matrices", "SystemMatrices", "discretize",
           "DiscreteSystem", "N_STATES"]

N_STATES = 4


@dataclasses.dataclass(frozen=True)
class VMParams:
    """Model parameters.

    The defaults are the *paper set* (SPEC §1): the one consistent set that reproduces the
    paper's printed P_p and Ξ. The study text says v = 1.2 m/s; v is configurable and the
    design is recomputed for it.

    Attributes
    ----------
    v : float
        Longitudinal velocity in m/s (> 0).
    L : float
        Distance between front and rear axle in m (> 0).
    alpha_e : float
        Reference orientation angle of the manipulator in rad.
    a_e : float
        Reference length of the manipulator in m (> 0).
    """

    v: float = 1.25
    L: float = 2.60
    alpha_e: float = 1.0961
    a_e: float = 2.88

    def __post_init__(self):
        for name in ("v", "L", "alpha_e", "a_e"):
            val = getattr(self, name)
            if not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ValueError(f"VMParams.{name}: expected a finite number, got {val!r}")
        for name in ("v", "L", "a_e"):
            if getattr(self, name) <= 0:
                raise ValueError(f"VMParams.{name}: must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VMParams":
        if not isinstance(d, dict):
            raise ValueError("params: expected a JSON object")
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"params: unknown field(s) {sorted(unknown)}")
        kwargs = {}
        for k, val in d.items():
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise ValueError(f"params.{k}: expected a number, got {val!r}")
            kwargs[k] = float(val)
        return cls(**kwargs)


PAPER_PARAMS = VMParams()


@dataclasses.dataclass(frozen=True)
class SystemMatrices:
    """``ẋ = A x + B_a u_a + B_h u_h``; shapes (4, 4), (4, 1), (4, 2)."""

    A: np.ndarray
    B_a: np.ndarray
    B_h: np.ndarray

    @property
    def B(self) -> np.ndarray:
        """Stacked input matrix ``[B_a, B_h]``, shape (4, 3)."""
        return np.hstack([self.B_a, self.B_h])


def system_matrices(params: VMParams = PAPER_PARAMS) -> SystemMatrices:
    """Continuous-time matrices of the error model.

    .. math::
        A = \\begin{bmatrix}0&0&0&0\\\\0&-1&0&0\\\\0&0&0&v\\\\0&0&0&0\\end{bmatrix},\\quad
        B_a = [Lv, 0, 0, v]^T,\\quad
        B_h = \\begin{bmatrix}\\sin α_e & a_e\\cos α_e\\\\0&1\\\\0&0\\\\0&0\\end{bmatrix}

    v sits at (row 3, col 4) (``ḋ_v = v·dθ``), not at (3, 3) as printed (erratum 1).

    Examples
    --------
    >>> m = system_matrices()
    >>> m.A.shape, m.B_a.shape, m.B_h.shape
    ((4, 4), (4, 1), (4, 2))
    >>> float(m.A[2, 3])
    1.25
    """
    v, L, al, ae = params.v, params.L, params.alpha_e, params.a_e
    A = np.zeros((4, 4))
    A[1, 1] = -1.0
    A[2, 3] = v
    B_a = np.array([[L * v], [0.0], [0.0], [v]])
    B_h = np.array([[math.sin(al), ae * math.cos(al)], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    return SystemMatrices(A=A, B_a=B_a, B_h=B_h)


@dataclasses.dataclass(frozen=True)
class DiscreteSystem:
    """``x[k+1] = Ad x[k] + Bd u[k]`` under a zero-order hold of ``u`` over ``dt``."""

    Ad: np.ndarray
    Bd: np.ndarray
    dt: float


def discretize(A, B, dt: float) -> DiscreteSystem:
    """Exact zero-order-hold discretisation via the block matrix exponential.

    .. math::
        \\exp\\left(\\begin{bmatrix}A & B\\\\0&0\\end{bmatrix} dt\\right)
        = \\begin{bmatrix}A_d & B_d\\\\0 & I\\end{bmatrix}

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    dt : float
        Sample time in s (> 0).

    Examples
    --------
    >>> import numpy as np
    >>> d = discretize([[0.0]], [[1.0]], 0.04)
    >>> bool(np.isclose(d.Bd[0, 0], 0.04))
    True
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: expected a positive finite number, got {dt!r}")
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = scipy.linalg.expm(M * dt)
    return DiscreteSystem(Ad=E[:n, :n], Bd=E[:n, n:], dt=float(dt))
