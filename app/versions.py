"""Versions of the libraries a design was computed with (recorded in the design JSON)."""
from __future__ import annotations

import importlib.metadata
import platform


def library_versions() -> dict:
    out = {"python": platform.python_version()}
    for name in ("lisc", "numpy", "scipy", "cvxpy", "clarabel"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out
