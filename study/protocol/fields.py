"""Reading the fields of a study file: each reader names the field it refuses."""
from __future__ import annotations

import math

__all__ = ["ConfigError", "number", "bounds"]


class ConfigError(ValueError):
    """The study config is malformed; the message names the field."""


def number(d, key, default, *, positive=False, prob=False):
    val = d.get(key, default)
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise ConfigError(f"{key}: expected a number, got {val!r}")
    if positive and val <= 0:
        raise ConfigError(f"{key}: expected > 0, got {val}")
    if prob and not (0 < val < 1):
        raise ConfigError(f"{key}: expected 0 < {key} < 1, got {val}")
    return float(val)


def bounds(d, key, default):
    val = d.get(key, list(default))
    if (not isinstance(val, (list, tuple)) or len(val) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in val)):
        raise ConfigError(f"{key}: expected [low, high], got {val!r}")
    lo, hi = float(val[0]), float(val[1])
    if not lo < 0 < hi:
        raise ConfigError(f"{key}: expected low < 0 < high, got [{lo}, {hi}]")
    return (lo, hi)
