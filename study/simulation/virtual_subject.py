"""Virtual subjects: the paper's ground-truth human as an LQ player (paper: "Ground Truth
Human Model"), best-responding to the automation's policy of each condition, with a
reaction delay, motor noise and per-subject variability drawn from a seeded cohort.

They drive headless runs, the pilot, and the load and browser tests, always through the
same input path as a person: axes in [−1, 1], then the deadzone and the rate limits.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from controllers import ControllerSet, HumanModel, PAPER_HUMAN, VMParams
from controllers.human_input import InputMap
from controllers.lq_human import NOISE_TAU_S, best_response_gain, draw_lq_humans, internal_model

__all__ = ["SubjectTraits", "CohortModel", "COHORT", "COHORT_NOTE", "draw_cohort",
           "draw_lq_cohort",
           "VirtualSubject",
           "best_response_gain"]


@dataclasses.dataclass(frozen=True)
class SubjectTraits:
    """One virtual subject. Defaults are the cohort's centre (documented choices).

    q_scale : multiplies the human's Q_h (how much they care about the errors)
    delay_s : reaction delay (default 0.2 s)
    noise_sd : motor noise on each axis (axis units, low-pass filtered with tau 0.15 s)
    seed : the subject's own noise stream
    """

    q_scale: float = 1.0
    delay_s: float = 0.2
    noise_sd: float = 0.05
    seed: int = 0
    noise_gain: float = 0.0      # signal-dependent motor noise: sd = noise_sd + gain·|axis|
    threshold_m: float = 0.0     # perceptual deadband on the tip's error d_m (m)
    bias: float = 0.0            # a constant offset of the in/out axis (axis units)
    lapse_per_min: float = 0.0   # brief input drop-outs (lapses) per minute
    lapse_s: float = 0.8         # their mean length (s)
    prediction: float = 1.0      # how much of its own delay the subject predicts (0–1)
    learning: float = 0.0        # the deadband shrinks by this fraction over the runs
    fatigue: float = 0.0         # the motor noise grows by this fraction per run
    # Automation-blind: steers by NC's best response and internal model in every condition
    # (a blinded subject is not told what helps; the server pilot's subjects do the same).
    blind: bool = False          # steers as if the vehicle did not help (NC's model everywhere)


@dataclasses.dataclass(frozen=True)
class CohortModel:
    """The trait distributions of a virtual cohort (docs/virtual-subjects.md).

    People are not LQ-optimal: each subject has a *skill* k, log-normal with σ = ``skill_sigma``
    around 1 (drawn by stratified sampling, so that even 16 subjects span the population's
    spread), and k scales together what makes them worse: the perceptual threshold below
    which an error of the tip goes unnoticed (``threshold_m``·k), the motor noise
    (``noise_sd``·k), the rate of lapses (``lapse_per_min``·k) and, inversely, how hard they
    steer (LQ weight ``q_scale``/k²). The rest varies independently. ``threshold_m`` and
    ``skill_sigma`` are fitted on the paper's NC condition only (``bench/calibrate_cohort.py``);
    FISC and LISC then follow from the controllers.
    """

    threshold_m: float = 0.8           # fitted: NC mean RMSE 0.502 m
    skill_sigma: float = 0.8           # fitted: NC between-subject SD 0.264 m
    threshold_max_m: float = 1.5       # an error of half the arm's reach is always seen
    q_scale: float = 0.05
    q_sigma: float = 0.1
    delay_s: tuple = (0.2, 0.35)
    noise_sd: float = 0.06
    noise_gain: tuple = (0.05, 0.15)
    bias_sd: float = 0.03
    lapse_per_min: float = 1.5
    lapse_s: float = 0.8
    prediction: tuple = (0.5, 1.0)
    learning: tuple = (0.0, 0.3)
    fatigue: tuple = (0.0, 0.05)
    #: fitted on FISC's mean (its bound): the share of subjects who steer as if the vehicle
    #: did not help (blinded, they are not told what runs; docs/virtual-subjects.md)
    blind_share: float = 1.0

    def __post_init__(self):
        if not (0.0 <= self.blind_share <= 1.0):
            raise ValueError(f"blind_share: expected 0 ≤ share ≤ 1, got {self.blind_share!r}")

    def to_dict(self) -> dict:
        return {
            "skill k": f"lognormal(0, {self.skill_sigma}), stratified over the cohort",
            "threshold_m": f"min({self.threshold_max_m}, {self.threshold_m}·k·U(0.95, 1.05)) m",
            "q_scale": f"{self.q_scale}/k²·lognormal(0, {self.q_sigma})",
            "delay_s": f"U{self.delay_s} s",
            "noise_sd": f"{self.noise_sd}·k·U(0.9, 1.1) axis units (low-pass 0.15 s)",
            "noise_gain": f"U{self.noise_gain} (signal-dependent noise per axis unit)",
            "bias": f"N(0, {self.bias_sd}) axis units",
            "lapse_per_min": f"{self.lapse_per_min}·k·U(0.5, 1.5), each ~Exp({self.lapse_s} s)",
            "prediction": f"U{self.prediction} of the delay predicted",
            "learning": f"U{self.learning}: the threshold shrinks by it over the runs",
            "fatigue": f"U{self.fatigue}: the noise grows by it per run",
            "blind": f"Bernoulli({self.blind_share}): steers by NC's best response and "
                     f"internal model in every condition"}


COHORT = CohortModel()

#: What the pilot's cohort model was fitted on (the report and docs/virtual-subjects.md).
COHORT_NOTE = ("the calibrated cohort: threshold and skill spread fitted on the paper's NC "
               "mean and SD, the share of automation-blind subjects on FISC's mean; LISC held "
               "out of every fit (its figures are a prediction)")


def draw_cohort(n: int, rng: np.random.Generator, model: CohortModel = COHORT) -> list:
    """n subjects from ``model`` (seeded by ``rng``)."""
    import scipy.stats as ss
    if n < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n}")
    u = (rng.permutation(n) + 0.5) / n    # the strata's centres, in a random order
    skill = np.exp(model.skill_sigma * ss.norm.ppf(u))
    out = []
    for k in skill:
        out.append(SubjectTraits(
            q_scale=float(model.q_scale / k ** 2 * np.exp(rng.normal(0, model.q_sigma))),
            delay_s=float(rng.uniform(*model.delay_s)),
            noise_sd=float(model.noise_sd * k * rng.uniform(0.9, 1.1)),
            seed=int(rng.integers(0, 2 ** 31 - 1)),
            noise_gain=float(rng.uniform(*model.noise_gain)),
            threshold_m=float(min(model.threshold_max_m,
                                  model.threshold_m * k * rng.uniform(0.95, 1.05))),
            bias=float(rng.normal(0, model.bias_sd)),
            lapse_per_min=float(model.lapse_per_min * k * rng.uniform(0.5, 1.5)),
            lapse_s=model.lapse_s,
            prediction=float(rng.uniform(*model.prediction)),
            learning=float(rng.uniform(*model.learning)),
            fatigue=float(rng.uniform(*model.fatigue))))
    # drawn after every other trait, so that the share changes no other draw (NC is the
    # same cohort whatever blind_share is)
    blind = rng.random(n) < model.blind_share
    return [dataclasses.replace(t, blind=bool(b)) for t, b in zip(out, blind)]


def draw_lq_cohort(n: int, rng: np.random.Generator) -> list:
    """The paper's ground-truth human instead (an LQ best response with delay and noise
    only): q_scale ~ logN(0, 0.3), delay ~ U(0.15, 0.3) s, noise ~ U(0.02, 0.1). Nearly
    optimal and nearly alike: between-subject SDs 30–70× the paper's smaller, so not for
    planning; kept to check the controllers against the model they were designed for."""
    if n < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n}")
    return [SubjectTraits(q_scale=h.q_scale, delay_s=h.delay_s, noise_sd=h.noise_sd, seed=h.seed)
            for h in draw_lq_humans(n, rng)]


class VirtualSubject:
    """Produces the axes for each tick from what it perceived ``delay_s`` ago.

    Like the optimal-control model of the human operator (Kleinman, Baron and Levison), the
    subject does not act on the stale picture: it predicts the present state from it with
    its internal model of the loop and the commands it gave since, and applies its LQ gain
    to the prediction. Disturbances it has not seen yet (a step of the red line, a curve)
    reach it only after the delay. Motor noise is added to the axes.

    Call :meth:`act` once per tick with the current state x and the automation's u_a; it
    returns ``(axis_0, axis_1)``.
    """

    def __init__(self, traits: SubjectTraits, condition: str, cs: ControllerSet,
                 params: VMParams, *, input_map: InputMap = InputMap(), dt: float = 0.04,
                 human: HumanModel = PAPER_HUMAN, run_index: int | None = None):
        self.traits = traits
        self.condition = condition
        self.input_map = input_map
        # the loop the subject believes they are in: an automation-blind subject steers by
        # NC's best response and internal model whatever runs
        believed = "NC" if traits.blind else condition
        self.K = best_response_gain(believed, cs, params, human, traits.q_scale)
        self._negK = -self.K
        self._uses_ua = self.K.shape[1] == 5
        self._delay = max(0, int(round(traits.delay_s / dt)))
        self._zero = np.zeros(self.K.shape[1])
        self._buf = [self._zero] * (self._delay + 1)
        self._M, self._N = internal_model(believed, cs, params, dt)
        self._i = 0
        # Each run its own noise stream (run_index None: the subject's one stream).
        self._rng = np.random.default_rng(traits.seed if run_index is None
                                          else [traits.seed, int(run_index)])
        self._rho = math.exp(-dt / NOISE_TAU_S)
        r = 0 if run_index is None else int(run_index)
        self._noise_scale = (traits.noise_sd * (1 + traits.fatigue * r)
                             * math.sqrt(1 - self._rho ** 2))
        self._noise_gain = traits.noise_gain * (1 + traits.fatigue * r) * math.sqrt(1 - self._rho ** 2)
        self._threshold = traits.threshold_m * (1 - traits.learning * (1 - math.exp(-r / 2)))
        self._predict = p = max(0, min(self._delay, int(round(traits.prediction * self._delay))))
        # The prediction over p ticks in one step (the pilot's hottest line when it was p
        # steps of the model): M^p s + Σ_k M^(p−1−k) N c_k over the last p commands c_k,
        # oldest first, which _recent holds.
        self._Mp = np.linalg.matrix_power(self._M, p)
        H, Mk = [], np.eye(self._M.shape[0])
        for _ in range(p):
            H.append(Mk @ self._N)
            Mk = Mk @ self._M
        self._H = np.hstack(H[::-1]) if p else None
        self._recent = np.zeros((p, 2))
        self._lapse_p = traits.lapse_per_min / 60.0 * dt     # a lapse starts this tick
        self._lapse_left = 0
        self._lapse_mean = max(1.0, traits.lapse_s / dt)
        self._n0 = self._n1 = 0.0      # the motor noise's two axes (AR(1))

    def act(self, x, u_a: float) -> tuple:
        z = np.empty(self.K.shape[1])
        z[:4] = x
        if self._uses_ua:
            z[4] = u_a
        i, n = self._i, self._delay + 1
        self._buf[i % n] = z
        seen = self._buf[(i + 1) % n] if i >= self._delay else self._zero
        # Predict the present from the delayed picture and the commands given since (as
        # much of the delay as this subject predicts).
        p = self._predict
        if p:
            seen = self._Mp @ seen + self._H @ self._recent.reshape(-1)
        if self._threshold > 0:   # errors below the threshold go unnoticed
            e = float(seen[0])
            if not p:
                seen = seen.copy()
            seen[0] = math.copysign(max(abs(e) - self._threshold, 0.0), e)
        u_h = self._negK @ seen
        if p:
            self._recent[:-1] = self._recent[1:]
            self._recent[-1] = u_h
        self._i = i + 1
        ax0, ax1 = self.input_map.to_axes(u_h)
        ax0 += self.traits.bias
        w0, w1 = self._rng.standard_normal(2).tolist()
        rho, ns, ng = self._rho, self._noise_scale, self._noise_gain
        self._n0 = rho * self._n0 + (ns + ng * abs(ax0)) * w0
        self._n1 = rho * self._n1 + (ns + ng * abs(ax1)) * w1
        if self._lapse_left <= 0 and self._lapse_p > 0 and self._rng.random() < self._lapse_p:
            self._lapse_left = int(self._rng.exponential(self._lapse_mean)) + 1
        if self._lapse_left > 0:     # a lapse: the hands rest
            self._lapse_left -= 1
            if p:
                self._recent[-1] = 0.0
            return (0.0, 0.0)
        return (max(-1.0, min(1.0, ax0 + self._n0)), max(-1.0, min(1.0, ax1 + self._n1)))
