"""Blinding: neutral labels mapped per subject (SPEC §5)."""
from __future__ import annotations

import numpy as np

__all__ = ["NEUTRAL_LABELS", "assign_labels"]

NEUTRAL_LABELS = ("Controller A", "Controller B", "Controller C")


def assign_labels(conditions, rng: np.random.Generator) -> dict:
    """A random bijection condition → neutral label (drawn from ``rng``)."""
    conditions = list(conditions)
    if len(conditions) > len(NEUTRAL_LABELS):
        raise ValueError("more conditions than neutral labels")
    perm = rng.permutation(len(conditions))
    return {c: NEUTRAL_LABELS[int(p)] for c, p in zip(conditions, perm)}
