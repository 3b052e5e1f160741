"""The references of a run (SPEC §4): the vehicle path (gray line) and the manipulator-tip
path (red line), sampled at the loop rate.

The gray line is straight with gentle curves (curvature κ(s), |κ| ≤ 0.008 1/m, radius
≥ 125 m). The red line runs beside it at the arm's nominal reach; its lateral offset
``r_m(s)`` from that nominal is the task: **step** tracks jump between levels, **V** tracks
make triangular excursions. Both enter the error dynamics as disturbances: κ through the
steering channel (following a curve needs δ = κ), r_m by ``d_m ← d_m − Δr_m`` (a step of the
red line makes d_m jump).

Defaults are documented choices, fixed per type (every subject drives the same course):
step levels in [−0.8, 0.8] m with changes of at least 0.3 m, held 8–12 s; V excursions of
0.5–1.0 m peak, 6–10 s long, 3–6 s apart; 5 s of straight, level road first.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["TrackConfig", "Track", "make_track", "TRAJECTORY_TYPES", "DEFAULT_SEEDS", "TICK_S",
           "FAMILIARISATION_SEED"]

TRAJECTORY_TYPES = ("step", "v")
#: One fixed course per type.
DEFAULT_SEEDS = {"step": 101, "v": 202}
#: The familiarisation's own step course (not the trial step course's first part).
FAMILIARISATION_SEED = 303
#: The tick of every run, s (SPEC: a fixed 25 Hz); the pages get it from the server.
TICK_S = 0.04


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    kind: str = "step"
    duration: float = 100.0
    v: float = 1.25
    dt: float = TICK_S
    seed: int | None = None
    lead_in: float = 5.0
    step_level_max: float = 0.8
    step_min_change: float = 0.3
    step_hold: tuple = (8.0, 12.0)
    v_peak: tuple = (0.5, 1.0)
    v_length: tuple = (6.0, 10.0)
    v_gap: tuple = (3.0, 6.0)
    curve_kappa_max: float = 0.008
    curve_length: tuple = (20.0, 40.0)
    curve_gap: tuple = (15.0, 30.0)
    nominal_reach: float = 2.56  # a_e·sin α_e at the paper set: the red line's lateral distance

    def __post_init__(self):
        if self.kind not in TRAJECTORY_TYPES:
            raise ValueError(f"trajectory: expected one of {TRAJECTORY_TYPES}, got {self.kind!r}")
        for name in ("duration", "v", "dt"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"{name}: expected a positive number, got {val!r}")


@dataclasses.dataclass(frozen=True)
class Track:
    """A sampled course: arrays of length ``n = round(duration/dt) + 1`` (the last is the end).

    Attributes
    ----------
    t, s : time (s) and path coordinate (m, ``s = v·t``)
    kappa : curvature of the gray line (1/m)
    r_m : lateral offset of the red line from its nominal (m, positive outward = right)
    X, Y, psi : world position (m) and heading (rad) of the gray line at s
    """

    config: TrackConfig
    t: np.ndarray
    s: np.ndarray
    kappa: np.ndarray
    r_m: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    psi: np.ndarray

    @property
    def n_ticks(self) -> int:
        """Ticks in a run (the last sample is the end state)."""
        return len(self.t) - 1

    def red_line(self) -> tuple:
        """World (X, Y) of the red line: right of the gray line at the nominal reach + r_m."""
        off = -self.config.nominal_reach - self.r_m
        return self.X - np.sin(self.psi) * off, self.Y + np.cos(self.psi) * off


def _draw(rng, lo_hi):
    return float(rng.uniform(*lo_hi))


def make_track(config: TrackConfig = TrackConfig()) -> Track:
    """Sample the course of ``config`` (seeded; default one fixed seed per type)."""
    c = config
    seed = DEFAULT_SEEDS[c.kind] if c.seed is None else int(c.seed)
    rng = np.random.default_rng(seed)
    n = int(round(c.duration / c.dt))
    t = np.arange(n + 1) * c.dt
    s = c.v * t
    r_m = np.zeros(n + 1)
    if c.kind == "step":
        tk, level = c.lead_in, 0.0
        while tk < c.duration:
            new = level
            while abs(new - level) < c.step_min_change:
                new = float(rng.uniform(-c.step_level_max, c.step_level_max))
            level = new
            r_m[t >= tk] = level
            tk += _draw(rng, c.step_hold)
    else:
        tk = c.lead_in
        while tk < c.duration:
            length = _draw(rng, c.v_length)
            peak = _draw(rng, c.v_peak) * (1 if rng.random() < 0.5 else -1)
            half = length / 2
            inside = (t >= tk) & (t < tk + length)
            r_m[inside] = peak * (1 - np.abs(t[inside] - tk - half) / half)
            tk += length + _draw(rng, c.v_gap)
    # Gentle curves: raised-cosine curvature bumps after the lead-in.
    kappa = np.zeros(n + 1)
    sk = c.v * c.lead_in + _draw(rng, c.curve_gap) * 0.5
    s_end = s[-1]
    while sk < s_end:
        length = _draw(rng, c.curve_length)
        amp = float(rng.uniform(0.4, 1.0)) * c.curve_kappa_max * (1 if rng.random() < 0.5 else -1)
        inside = (s >= sk) & (s < sk + length)
        kappa[inside] = amp * 0.5 * (1 - np.cos(2 * np.pi * (s[inside] - sk) / length))
        sk += length + _draw(rng, c.curve_gap)
    ds = c.v * c.dt
    psi = np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
    X = np.concatenate([[0.0], np.cumsum(np.cos(psi[:-1]) * ds)])
    Y = np.concatenate([[0.0], np.cumsum(np.sin(psi[:-1]) * ds)])
    return Track(config=c, t=t, s=s, kappa=kappa, r_m=r_m, X=X, Y=Y, psi=psi)
