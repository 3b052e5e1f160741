"""The three conditions' controllers in the loop (SPEC §3), behind one interface.

Each controller declares what it may measure. The loop builds that measurement and nothing
else: NC and LISC receive a :class:`VehicleMeasurement` (d_v, dθ only; the type has no
other fields), FISC a :class:`FullMeasurement`. So LISC cannot read a manipulator state even
by mistake.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .lisc import LISCController
from .pipeline import ControllerSet

__all__ = ["CONDITIONS", "VehicleMeasurement", "FullMeasurement", "NCController",
           "FISCController", "LISCRuntime", "make_controller", "measure"]

CONDITIONS = ("NC", "FISC", "LISC")


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleMeasurement:
    """What a real vehicle measures: lateral and heading error against the gray line."""

    d_v: float
    d_theta: float


@dataclasses.dataclass(frozen=True, slots=True)
class FullMeasurement:
    """The whole state ``[d_m, dα, d_v, dθ]``: only available in simulation."""

    x: tuple


def measure(kind: str, x) -> VehicleMeasurement | FullMeasurement:
    if kind == "vehicle":
        return VehicleMeasurement(float(x[2]), float(x[3]))
    if kind == "full":
        return FullMeasurement(tuple(float(v) for v in x))
    raise ValueError(f"measurement kind: expected 'vehicle' or 'full', got {kind!r}")


class NCController:
    """``u_a = −K_NC·[d_v, dθ]``."""

    needs = "vehicle"

    def __init__(self, K_NC):
        k = np.asarray(K_NC, dtype=float).reshape(2)
        self._k0, self._k1 = float(k[0]), float(k[1])

    def reset(self) -> None:
        pass

    def step(self, m: VehicleMeasurement, u_h, dt: float) -> float:
        return -(self._k0 * m.d_v + self._k1 * m.d_theta)


class FISCController:
    """``u_a = −K_FI·x`` (needs the manipulator states)."""

    needs = "full"

    def __init__(self, K_FI):
        self._k = tuple(float(v) for v in np.asarray(K_FI, dtype=float).reshape(4))

    def reset(self) -> None:
        pass

    def step(self, m: FullMeasurement, u_h, dt: float) -> float:
        k, x = self._k, m.x
        return -(k[0] * x[0] + k[1] * x[1] + k[2] * x[2] + k[3] * x[3])


class LISCRuntime:
    """LISC from (d_v, dθ), its own u_a and the human's inputs (eq. newMethodLinControllerIntegral)."""

    needs = "vehicle"

    def __init__(self, K_LI, Xi_a, Xi_h, *, update: str = "lagged"):
        self._c = LISCController(K_LI, Xi_a, Xi_h, update=update)

    @property
    def u_a(self) -> float:
        return self._c.u_a

    def reset(self) -> None:
        self._c.reset()

    def step(self, m: VehicleMeasurement, u_h, dt: float) -> float:
        return self._c.step((m.d_v, m.d_theta), u_h, dt)


def make_controller(condition: str, cs: ControllerSet):
    """The runtime controller of ``condition`` (one of :data:`CONDITIONS`) from a controller set."""
    if condition == "NC":
        return NCController(cs.K_NC)
    if condition == "FISC":
        return FISCController(cs.K_FI)
    if condition == "LISC":
        return LISCRuntime(cs.K_LI, cs.Xi_a, cs.Xi_h, update=cs.lisc_update)
    raise ValueError(f"condition: expected one of {CONDITIONS}, got {condition!r}")
