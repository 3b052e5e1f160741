"""Human input: normalised axes in [−1, 1] to the arm rates ``u_h = [ȧ, α̇]``."""
from __future__ import annotations

import dataclasses
import math

__all__ = ["InputMap", "HeldInput", "MAX_INPUT_AGE"]

#: Input older than this (s) counts as zero and is flagged.
MAX_INPUT_AGE = 0.2


@dataclasses.dataclass(frozen=True)
class InputMap:
    """Axis 0 (left/right) drives the arm length rate ȧ (right: extend, the tip moves right,
    away from the vehicle); axis 1 (up/down) drives the arm angle rate α̇ (up: forward).

    A deadzone removes stick drift; outside it the axis is rescaled so full deflection still
    gives the full rate.
    """

    max_rate_a: float = 0.8       # m/s
    max_rate_alpha: float = 0.5   # rad/s
    deadzone: float = 0.1

    def __post_init__(self):
        if not (0 <= self.deadzone < 1):
            raise ValueError(f"deadzone: expected 0 ≤ deadzone < 1, got {self.deadzone}")
        for name in ("max_rate_a", "max_rate_alpha"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")

    def _shape(self, a: float) -> float:
        a = -1.0 if a < -1.0 else (1.0 if a > 1.0 else a)
        mag = abs(a)
        if mag <= self.deadzone:
            return 0.0
        return math.copysign((mag - self.deadzone) / (1.0 - self.deadzone), a)

    def to_rates(self, axes) -> tuple:
        """``(ȧ, α̇)`` from ``axes = (a0, a1)``; axes are clipped to [−1, 1]."""
        # Extending (ȧ > 0) moves the tip right, i.e. d_m down: "right" on axis 0 extends.
        return (self.max_rate_a * self._shape(float(axes[0])),
                self.max_rate_alpha * self._shape(float(axes[1])))

    def to_axes(self, rates) -> tuple:
        """Inverse of :meth:`to_rates` (clipped): the axes that give ``rates``."""
        out = []
        for r, mx in ((rates[0], self.max_rate_a), (rates[1], self.max_rate_alpha)):
            u = max(-1.0, min(1.0, float(r) / mx))
            out.append(0.0 if u == 0 else math.copysign(self.deadzone + abs(u) * (1 - self.deadzone), u))
        return tuple(out)


class HeldInput:
    """The latest axes and when they arrived; older than :data:`MAX_INPUT_AGE` reads as zero."""

    def __init__(self, max_age: float = MAX_INPUT_AGE):
        self.max_age = max_age
        self.axes = (0.0, 0.0)
        self.time = -math.inf

    def set(self, axes, now: float) -> None:
        self.axes = (float(axes[0]), float(axes[1]))
        self.time = now

    def read(self, now: float) -> tuple:
        """``(axes, stale)``."""
        if now - self.time > self.max_age:
            return (0.0, 0.0), True
        return self.axes, False
