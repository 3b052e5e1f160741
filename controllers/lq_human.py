"""The paper's ground-truth human (paper: "Ground Truth Human Model") as an LQ player, and a
cohort of them driven through whole courses at once: the model LISC's task design is fitted
on (:mod:`controllers.lisc_task`).

The human best-responds to the condition's automation (:func:`best_response_gain`), sees
the loop ``delay`` ticks late and predicts the present from that picture with its internal
model of the loop and the commands it gave since (:func:`internal_model`), then goes through
the same input path as a person: axes in [−1, 1] with the stick's deadzone, low-passed motor
noise on the axes, the rate limits. :class:`LQCohort` runs many such humans over many
courses as one vectorised loop; it is the same human as ``study.simulation.virtual_subject``'s
``VirtualSubject`` with the LQ cohort's traits, tick for tick (tested).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.linalg

from .game import PAPER_HUMAN, HumanModel
from .human_input import InputMap
from .lisc import integrator_zoh, lisc_sampled
from .model import VMParams, discretize, system_matrices
from .riccati import lqr

__all__ = ["LQHuman", "draw_lq_humans", "best_response_gain", "internal_model", "LQCohort",
           "CohortRuns", "NOISE_TAU_S"]

#: The motor noise's low-pass time constant (s).
NOISE_TAU_S = 0.15


@dataclasses.dataclass(frozen=True)
class LQHuman:
    """One LQ human: ``q_scale`` multiplies Q_h, ``delay_s`` the reaction delay (s),
    ``noise_sd`` the motor noise on each axis (axis units), ``seed`` its noise stream."""

    q_scale: float
    delay_s: float
    noise_sd: float
    seed: int


def draw_lq_humans(n: int, rng: np.random.Generator) -> tuple:
    """n LQ humans: q_scale ~ logN(0, 0.3), delay ~ U(0.15, 0.3) s, noise ~ U(0.02, 0.1),
    drawn subject by subject from ``rng`` (the pilot's LQ cohort draws the same way)."""
    if n < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n}")
    return tuple(LQHuman(q_scale=float(np.exp(rng.normal(0, 0.3))),
                         delay_s=float(rng.uniform(0.15, 0.3)),
                         noise_sd=float(rng.uniform(0.02, 0.1)),
                         seed=int(rng.integers(0, 2 ** 31 - 1))) for _ in range(n))


def _nc_gain(cs) -> np.ndarray:
    K_a = np.zeros((1, 4))
    K_a[0, 2:] = np.asarray(cs.K_NC).reshape(2)
    return K_a


def best_response_gain(condition: str, cs, params: VMParams, human: HumanModel = PAPER_HUMAN,
                       q_scale: float = 1.0) -> np.ndarray:
    """The human's LQ best response to the condition's automation (``cs`` a
    :class:`~controllers.pipeline.ControllerSet`).

    NC and FISC are static policies ``u_a = −K x``: the human solves the CARE of
    ``(A − B_a K, B_h, q·Q_h, R_hh)``; the gain acts on x (2×4). LISC is dynamic: on
    ``z = [x, u_a]`` the automation is ``u̇_a = −K_LI x_e`` with x_κ formed from u_h, so the
    human solves the CARE of the augmented system; the gain acts on z (2×5).
    """
    m = system_matrices(params)
    Q = human.Q * q_scale
    if condition == "NC":
        return lqr(m.A - m.B_a @ _nc_gain(cs), m.B_h, Q, human.R_hh).K
    if condition == "FISC":
        return lqr(m.A - m.B_a @ np.asarray(cs.K_FI).reshape(1, 4), m.B_h, Q, human.R_hh).K
    if condition == "LISC":
        k = np.asarray(cs.K_LI).reshape(5)
        Xa, Xh = np.asarray(cs.Xi_a).reshape(2, 1), np.asarray(cs.Xi_h).reshape(2, 2)
        Az = np.zeros((5, 5))
        Az[:4, :4] = m.A
        Az[:4, 4:5] = m.B_a
        Az[4, 2:4] = -k[:2]
        Az[4, 4] = -(k[2] + k[3:] @ Xa[:, 0])
        Bz = np.vstack([m.B_h, -(k[3:] @ Xh).reshape(1, 2)])
        Qz = scipy.linalg.block_diag(Q, np.zeros((1, 1)))
        return lqr(Az, Bz, Qz, human.R_hh).K
    raise ValueError(f"condition: expected NC, FISC or LISC, got {condition!r}")


def internal_model(condition: str, cs, params: VMParams, dt: float, disc=None) -> tuple:
    """The human's internal model of the loop without them, ``z⁺ = M z + N u_h`` at dt.

    z is x (NC, FISC) or [x, w] (LISC, its integrator modelled exactly as the runtime runs
    it, :func:`controllers.lisc.lisc_sampled` with the set's ``lisc_update``).
    """
    d = disc if disc is not None else discretize(*_ab(params), dt)
    Bd_a, Bd_h = d.Bd[:, :1], d.Bd[:, 1:]
    if condition == "NC":
        return d.Ad - Bd_a @ _nc_gain(cs), Bd_h
    if condition == "FISC":
        return d.Ad - Bd_a @ np.asarray(cs.K_FI).reshape(1, 4), Bd_h
    if condition == "LISC":
        return lisc_sampled(d, cs.K_LI, cs.Xi_a, cs.Xi_h, dt, update=cs.lisc_update)
    raise ValueError(f"condition: expected NC, FISC or LISC, got {condition!r}")


def _ab(params):
    m = system_matrices(params)
    return m.A, m.B


def _automation(condition: str, cs, dt: float) -> tuple:
    """The automation as ``u_a = c·w + K_x·x + K_h·u_h``, ``w⁺ = a·w + L_x·x + L_h·u_h``
    (w scalar): ``(c, K_x (4,), K_h (2,), a, L_x (4,), L_h (2,))``."""
    z4, z2 = np.zeros(4), np.zeros(2)
    if condition == "NC":
        return 0.0, -_nc_gain(cs).reshape(4), z2, 0.0, z4, z2
    if condition == "FISC":
        return 0.0, -np.asarray(cs.K_FI, dtype=float).reshape(4), z2, 0.0, z4, z2
    k = np.asarray(cs.K_LI, dtype=float).reshape(5)
    ks = float(k[2] + k[3:] @ np.asarray(cs.Xi_a, dtype=float).reshape(2))
    a, b = integrator_zoh(ks, dt)
    Lx = np.array([0.0, 0.0, -b * k[0], -b * k[1]])
    Lh = -b * (k[3:] @ np.asarray(cs.Xi_h, dtype=float).reshape(2, 2))
    if cs.lisc_update == "lagged":      # apply w, then advance it
        return 1.0, z4, z2, a, Lx, Lh
    return a, Lx, Lh, a, Lx, Lh         # advance w, apply the new value


@dataclasses.dataclass(frozen=True)
class CohortRuns:
    """The runs of :meth:`LQCohort.run`, indexed ``[candidate, subject, course, tick]``.

    d_m, d_v : manipulator and vehicle lateral errors (m) at the start of each tick
    u_a : the automation's steering (rad) applied over each tick
    """

    d_m: np.ndarray
    d_v: np.ndarray
    u_a: np.ndarray

    def rmse(self, name: str = "d_m") -> np.ndarray:
        """``sqrt(mean(e²))`` per run, shape ``[candidate, subject, course]``."""
        e = getattr(self, name)
        return np.sqrt(np.mean(e * e, axis=-1))


class LQCohort:
    """LQ humans (``humans``, :class:`LQHuman`) on ``tracks`` (:class:`~controllers.references.Track`),
    every (subject, course) pair one run, simulated as one vectorised 25 Hz loop.

    The run of course j of a subject draws the noise stream ``[seed, run_index0 + j]`` as the
    virtual subject of the same traits does with ``run_index = run_index0 + j``. Each tick is
    the loop's (:class:`controllers.loop.ClosedLoop`): the human's axes, then u_h through the
    input map, the automation's u_a from [d_v, dθ] (or x) and u_h, the plant's ZOH step with
    the curvature and the red line's change.
    """

    def __init__(self, params: VMParams, humans, tracks, *, input_map: InputMap = InputMap(),
                 dt: float = 0.04, human: HumanModel = PAPER_HUMAN, run_index0: int = 1):
        self.params, self.humans, self.tracks = params, tuple(humans), tuple(tracks)
        if not self.humans or not self.tracks:
            raise ValueError("LQCohort: expected at least one human and one track")
        n = {tr.n_ticks for tr in self.tracks}
        if len(n) != 1:
            raise ValueError(f"tracks: expected one length, got {sorted(n)} ticks")
        self.T = n.pop()
        self.input_map, self.dt, self.human = input_map, float(dt), human
        self.disc = discretize(*_ab(params), dt)
        S, C = len(self.humans), len(self.tracks)
        self.delays = np.array([max(0, int(round(h.delay_s / dt))) for h in self.humans])
        rho = math.exp(-dt / NOISE_TAU_S)
        self._rho = rho
        # noise innovations [subject, course, tick, axis], scaled: sd·sqrt(1 − ρ²)·N(0, 1)
        W = np.empty((S, C, self.T, 2))
        for s, h in enumerate(self.humans):
            for j in range(C):
                g = np.random.default_rng([h.seed, run_index0 + j])
                W[s, j] = g.standard_normal((self.T, 2)) * (h.noise_sd * math.sqrt(1 - rho ** 2))
        self._W = W
        self._kappa = np.stack([tr.kappa[:self.T] for tr in self.tracks])        # (C, T)
        self._drm = np.stack([np.diff(tr.r_m[:self.T + 1]) for tr in self.tracks])

    def gains(self, condition: str, cs) -> list:
        """Each subject's best-response gain to ``cs`` under ``condition`` (scaled Q_h)."""
        return [best_response_gain(condition, cs, self.params, self.human, h.q_scale)
                for h in self.humans]

    def reference_lag(self, delays=None) -> np.ndarray:
        """``r_m[k] − r_m[k − D]`` per (subject, course, tick), D each subject's delay in ticks
        (or ``delays``): how far the red line moved in the last D ticks, which a controller
        that learns of it only through the human cannot know yet (bench/lisc_bound.py)."""
        D = self.delays if delays is None else np.asarray(delays, dtype=int)
        out = np.zeros((len(self.humans), len(self.tracks), self.T))
        for j, tr in enumerate(self.tracks):
            r = tr.r_m[:self.T]
            for s, d in enumerate(D):
                out[s, j] = r - np.concatenate([np.zeros(d), r[:self.T - d]]) if d else 0.0
        return out

    def run(self, condition: str, sets, *, u_a_offset=None) -> CohortRuns:
        """Every subject on every course under ``condition`` with each controller set of
        ``sets`` (a sequence; each its own best responses and internal model).
        ``u_a_offset`` (subject, course, tick), if given, is added to the automation's u_a
        (a known signal, e.g. :meth:`reference_lag` through a gain)."""
        sets = list(sets)
        S, C, T = len(self.humans), len(self.tracks), self.T
        Dm = int(self.delays.max())
        nz = 5 if condition == "LISC" else 4
        nv = nz + 2 * Dm
        G, auto = [], []
        for cs in sets:
            M, N = internal_model(condition, cs, self.params, self.dt, self.disc)
            for s, K in enumerate(self.gains(condition, cs)):
                D = int(self.delays[s])
                P = np.zeros((nz, nv))
                P[:, :nz] = np.linalg.matrix_power(M, D)
                Mp = np.eye(nz)
                for j in range(D - 1, -1, -1):      # cmd[k−D+j] enters through M^(D−1−j) N
                    P[:, nz + 2 * j: nz + 2 * j + 2] = Mp @ N
                    Mp = Mp @ M
                G.append(-K @ P)
            auto.append(_automation(condition, cs, self.dt))
        nC = len(sets)
        B = nC * S * C
        # per run (candidate, subject, course), flattened in that order
        Gr = np.repeat(np.asarray(G), C, axis=0)                       # (B, 2, nv)
        c0, Kx, Kh, a0, Lx, Lh = (np.repeat(np.asarray([p[i] for p in auto]), S * C, axis=0)
                                  for i in range(6))
        D = np.tile(np.repeat(self.delays, C), nC)
        W = np.tile(self._W.reshape(S * C, T, 2), (nC, 1, 1)).transpose(1, 0, 2)  # (T, B, 2)
        kap = np.tile(self._kappa, (nC * S, 1)).T.copy()                          # (T, B)
        drm = np.tile(self._drm, (nC * S, 1)).T.copy()
        off = (np.zeros((T, B)) if u_a_offset is None else
               np.tile(np.asarray(u_a_offset, dtype=float).reshape(S * C, T), (nC, 1)).T.copy())
        Ad, Bd = self.disc.Ad, self.disc.Bd
        AdT, Bda, BdhT = Ad.T.copy(), Bd[:, 0].copy(), Bd[:, 1:].T.copy()
        im = self.input_map
        mx = np.array([im.max_rate_a, im.max_rate_alpha])
        dz = im.deadzone
        rho = self._rho
        ar = np.arange(B)
        Z = np.zeros((T + Dm + 1, B, nz))
        Cm = np.zeros((T + 2 * Dm + 1, B, 2))    # the window reads up to Dm rows ahead (zeros)
        win = (Dm - D)[:, None] + np.arange(Dm)[None, :]                 # (B, Dm) row offsets
        x = np.zeros((B, 4))
        w = np.zeros(B)
        ua = np.zeros(B)
        n = np.zeros((B, 2))
        v = np.zeros((B, nv))
        out_m, out_v, out_u = np.empty((T, B)), np.empty((T, B)), np.empty((T, B))
        for k in range(T):
            kk = k + Dm
            Z[kk, :, :4] = x
            if nz == 5:
                Z[kk, :, 4] = ua
            v[:, :nz] = Z[kk - D, ar]
            if Dm:
                v[:, nz:] = Cm[k + win, ar[:, None]].reshape(B, 2 * Dm)
            uh = np.matmul(Gr, v[:, :, None])[:, :, 0]      # the human's command u_h
            Cm[kk] = uh
            u = np.minimum(np.maximum(uh / mx, -1.0), 1.0)   # InputMap.to_axes
            ax = np.where(u == 0.0, 0.0, np.sign(u) * (dz + np.abs(u) * (1 - dz)))
            n = rho * n + W[k]
            ax = np.minimum(np.maximum(ax + n, -1.0), 1.0)
            mag = np.abs(ax)                                 # InputMap.to_rates
            uh = np.where(mag <= dz, 0.0, np.sign(ax) * (mag - dz) / (1 - dz)) * mx
            ua = c0 * w + (Kx * x).sum(1) + (Kh * uh).sum(1) + off[k]
            w = a0 * w + (Lx * x).sum(1) + (Lh * uh).sum(1)
            out_m[k], out_v[k], out_u[k] = x[:, 0], x[:, 2], ua
            x = x @ AdT + (ua - kap[k])[:, None] * Bda + uh @ BdhT
            x[:, 0] -= drm[k]
        shape = (nC, S, C, T)
        return CohortRuns(d_m=out_m.T.reshape(shape), d_v=out_v.T.reshape(shape),
                          u_a=out_u.T.reshape(shape))
