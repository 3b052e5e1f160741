"""Argument checks shared by the design steps (scipy ``_are_validate_args`` style)."""
from __future__ import annotations

import numpy as np

__all__ = ["DesignError", "as_matrix", "check_square", "check_symmetric", "check_shape"]


class DesignError(RuntimeError):
    """A design step failed numerically (no stabilising solution, infeasible LMI, ...).

    Caller mistakes (wrong shapes, non-finite entries) raise ``ValueError`` instead.
    """


def as_matrix(M, name: str, *, ndim: int = 2) -> np.ndarray:
    """Return ``M`` as a finite float array with ``ndim`` dimensions, or raise ValueError."""
    arr = np.array(M, dtype=float)
    if arr.ndim == 1 and ndim == 2:
        arr = arr.reshape(-1, 1)
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d array but found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite entries")
    return arr


def check_shape(M: np.ndarray, shape: tuple, name: str) -> None:
    if M.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)} but found {M.shape}")


def check_square(M: np.ndarray, name: str) -> int:
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"{name}: expected a square matrix but found shape {M.shape}")
    return M.shape[0]


def check_symmetric(M: np.ndarray, name: str) -> np.ndarray:
    """Raise unless ``M`` is symmetric to a relative tolerance; return its symmetric part."""
    check_square(M, name)
    n1 = np.linalg.norm(M, 1)
    if np.linalg.norm(M - M.T, 1) > np.spacing(max(n1, 1.0)) * 100:
        raise ValueError(f"{name}: expected a symmetric matrix")
    return (M + M.T) / 2
