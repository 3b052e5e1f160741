"""The plant step and the world poses a viewer needs (SPEC §1, §4)."""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from .model import PAPER_PARAMS, VMParams, discretize, system_matrices

__all__ = ["Plant", "Poses", "poses"]


@dataclasses.dataclass(frozen=True)
class Plant:
    """The error model discretised exactly (ZOH) at ``dt``.

    :meth:`step` is pure: ``x[k+1] = A_d x[k] + B_d [u_a − κ, u_h]`` then the red line's
    change ``Δr_m`` is subtracted from d_m.
    """

    params: VMParams
    dt: float
    Ad: np.ndarray
    Bd: np.ndarray

    @classmethod
    def make(cls, params: VMParams = PAPER_PARAMS, dt: float = 0.04) -> "Plant":
        m = system_matrices(params)
        d = discretize(m.A, m.B, dt)
        Ad, Bd = d.Ad.copy(), d.Bd.copy()
        Ad.setflags(write=False)
        Bd.setflags(write=False)
        return cls(params=params, dt=dt, Ad=Ad, Bd=Bd)

    def step(self, x, u_a: float, u_h, *, kappa: float = 0.0, dr_m: float = 0.0) -> np.ndarray:
        """Advance one tick.

        Parameters
        ----------
        x : (4,) state ``[d_m, dα, d_v, dθ]``
        u_a : steering angle δ (rad) held over the tick
        u_h : (2,) ``[ȧ, α̇]`` held over the tick
        kappa : road curvature over the tick (1/m); the steering that follows it is δ = κ
        dr_m : change of the red line's offset at the end of the tick (m)
        """
        x0, x1, x2, x3 = x.tolist() if isinstance(x, np.ndarray) else map(float, x)
        u0, u1, u2 = float(u_a) - float(kappa), float(u_h[0]), float(u_h[1])
        # Python floats, not numpy: a 4 × 7 product through numpy cost 4 µs a tick in
        # array set-up, three times the arithmetic (the server steps every run 25 times a
        # second on one core).
        out = [a0 * x0 + a1 * x1 + a2 * x2 + a3 * x3 + b0 * u0 + b1 * u1 + b2 * u2
               for a0, a1, a2, a3, b0, b1, b2 in self._rows]
        out[0] -= float(dr_m)
        return np.array(out)

    @functools.cached_property
    def _rows(self) -> tuple:
        """``[A_d | B_d]`` row by row as Python floats (for :meth:`step`)."""
        if self.Ad.shape != (4, 4) or self.Bd.shape != (4, 3):
            raise ValueError(f"plant: expected A_d (4, 4) and B_d (4, 3), got "
                             f"{self.Ad.shape} and {self.Bd.shape}")
        return tuple(tuple(a) + tuple(b) for a, b in zip(self.Ad.tolist(), self.Bd.tolist()))


@dataclasses.dataclass(frozen=True)
class Poses:
    """World poses (x forward, y left, z up; m, rad) of one sample, frames as ``T_world_*``."""

    vehicle_xy: tuple
    vehicle_heading: float
    arm_base_xy: tuple
    tip_xy: tuple
    gray_xy: tuple
    red_xy: tuple


def poses(track, k: int, x) -> Poses:
    """Poses at sample k from the path coordinate, the references and the errors.

    Sign conventions (from the model): dθ > 0 turns left (``ḋθ = v·δ``), so ``d_v > 0`` is
    left of the gray line. The arm is on the right; extending it (``ȧ > 0``) raises d_m
    (``ḋ_m = sin α_e·ȧ + …``), so ``d_m > 0`` is *outward*, right of the red line. The red
    line sits the nominal reach right of the gray line plus ``r_m`` (also outward positive).
    The arm base is on the vehicle's right flank.
    """
    X, Y, psi = float(track.X[k]), float(track.Y[k]), float(track.psi[k])
    nx, ny = -math.sin(psi), math.cos(psi)
    d_m, d_v, d_th = float(x[0]), float(x[2]), float(x[3])
    vx, vy = X + nx * d_v, Y + ny * d_v
    head = psi + d_th
    red_off = -track.config.nominal_reach - float(track.r_m[k])
    rx, ry = X + nx * red_off, Y + ny * red_off
    tx, ty = rx - nx * d_m, ry - ny * d_m
    bx, by = vx + math.sin(head) * 0.9, vy - math.cos(head) * 0.9
    return Poses(vehicle_xy=(vx, vy), vehicle_heading=head, arm_base_xy=(bx, by),
                 tip_xy=(tx, ty), gray_xy=(X, Y), red_xy=(rx, ry))
