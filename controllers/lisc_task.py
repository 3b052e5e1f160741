r"""Step 4 for a study: LISC designed for the task it is run for (``lisc design --objective
task``, the default for studies; ``--objective mismatch`` is :func:`controllers.lisc.design_lisc`,
kept for reproduction).

Why not the mismatch objective. Ξ_h is invertible, so every LISC is

.. math::
    \dot u_a = -k_s\,\big(u_a - g_v [d_v, dθ]^T - g_h u_h\big)

with five free numbers (the speed k_s in 1/s and the static gains g_v, g_h; eq.
newMethodLinControllerIntegral in these coordinates); Ξ only changes how a regulariser
weighs them. Reproducing FISC's u_a from x0 ~ N(0, I) decides too little: the mismatch has a
floor (u_a(0) = 0, the tick's lag) and the regulariser ends up choosing the design
(docs/lisc-xi.md). So this step minimises what the study measures instead:

.. math::
    \min_p\ J(p) = \frac{\overline{\mathrm{RMSE}}_{d_m}(\mathrm{LISC}_p)}
                         {\overline{\mathrm{RMSE}}_{d_m}(\mathrm{FISC})}
    \quad\text{s.t.}\quad
    \overline{\mathrm{RMSE}}_{d_v}(\mathrm{LISC}_p) \le \overline{\mathrm{RMSE}}_{d_v}(\mathrm{FISC}),
    \quad r(p) \le r_{\max} = 0.995

over p = (log k_s, g_v, g_h). The bars are means over a seeded design cohort of LQ humans
(:class:`DesignCohort`, :class:`~controllers.lq_human.LQCohort`: each best-responds to the
candidate, with its reaction delay, prediction and motor noise) on the study's courses, run at
the study's tick with the sampled integrator the runtime will run (``update``,
:data:`controllers.lisc.LISC_UPDATES`). r(p) is the larger spectral radius of the sampled LISC
loop with the design-model human (the FI game's Nash K_h) and with the LQ best response to
the candidate (:func:`stability_radii`). The d_m objective does not care about d_v, so
without the radius bound the vehicle's lateral mode would be left to drift.

The solver is SLSQP (scipy) with central-difference gradients: the point and its 2·5
neighbours are one vectorised cohort run. Its convergence is checked (``res.success``), and so
are the constraints at the result; otherwise :class:`DesignError`. The start is the policy
inversion of the design-model human (:func:`policy_inversion`: ``x̂_m`` from ``u_h = −K_h x``,
then ``u_a* = −K_FI x̂``) at k_s = 20 s⁻¹. With the lag-free integrator the optimum has k_s
at its upper bound (500 s⁻¹, ``a = e^{−20}``: u_a settles within the tick), i.e. the static
law ``u_a = g_v·[d_v, dθ] + g_h·u_h``; K_LI's entries are then k_s times the static gains, so
read the design in (g_v, g_h).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.optimize

from ._validation import DesignError
from .game import PAPER_HUMAN, HumanModel
from .human_input import InputMap
from .lisc import LISC_UPDATES, LISCTarget, sampled_loops
from .lq_human import LQCohort, best_response_gain, draw_lq_humans, internal_model
from .model import VMParams, discretize, system_matrices
from .references import TRAJECTORY_TYPES, TrackConfig, make_track

__all__ = ["DesignCohort", "LISCTaskDesign", "design_lisc_task", "static_to_K_LI",
           "K_LI_to_static", "policy_inversion", "stability_radii", "MAX_RADIUS"]

#: Largest spectral radius of the sampled LISC loop a design may have (a margin to 1).
MAX_RADIUS = 0.995
#: The integrator speed's range (1/s) and the static gains' bound in the search.
K_S_RANGE = (1.0, 500.0)
G_MAX = 20.0


@dataclasses.dataclass(frozen=True)
class DesignCohort:
    """The LQ humans and courses the task design is fitted on (recorded in the design JSON).

    ``size`` humans drawn by :func:`~controllers.lq_human.draw_lq_humans` from
    ``default_rng(seed)`` (a seed of its own: the pilot's cohorts are seeds 0, 1, 2, so a
    pilot measures the design on people it was not fitted on), each driving every course of
    ``courses`` (the study's trajectory types, default seeds) for ``duration_s``.
    """

    size: int = 4
    seed: int = 2026
    courses: tuple = TRAJECTORY_TYPES
    duration_s: float = 100.0
    #: The design humans' stick deadzone. The study's is 0.1, but with it J is not continuous
    #: in the gains: where the human's command crosses zero the axis jumps from −0.1 to
    #: +0.1 and the motor noise on it is passed or swallowed, so the applied rate jumps by
    #: the noise; over a cohort's runs that leaves J rough at the 1e-3 level (its second
    #: differences at a step of 4e-3 change sign at random), which no gradient converges
    #: on. Without it J is smooth (second differences 3e-6 and constant); the pilot measures
    #: the design with the study's deadzone.
    deadzone: float = 0.0

    def __post_init__(self):
        if not (isinstance(self.size, int) and self.size >= 1):
            raise ValueError(f"cohort size: expected an integer ≥ 1, got {self.size!r}")
        bad = [c for c in self.courses if c not in TRAJECTORY_TYPES]
        if not self.courses or bad:
            raise ValueError(f"cohort courses: expected some of {TRAJECTORY_TYPES}, got "
                             f"{list(self.courses)}")
        if not (0 <= self.deadzone < 1):
            raise ValueError(f"cohort deadzone: expected 0 ≤ deadzone < 1, got {self.deadzone!r}")
        if not (self.duration_s > 0 and np.isfinite(self.duration_s)):
            raise ValueError(f"cohort duration_s: expected a positive number, got "
                             f"{self.duration_s!r}")

    def to_dict(self) -> dict:
        return {"model": "lq", "size": self.size, "seed": self.seed,
                "courses": list(self.courses), "duration_s": self.duration_s,
                "deadzone": self.deadzone,
                "draws": "q_scale ~ logN(0, 0.3), delay ~ U(0.15, 0.3) s, "
                         "noise ~ U(0.02, 0.1) axis units (controllers.lq_human)"}


def static_to_K_LI(k_s: float, g_v, g_h, Xi_a, Xi_h) -> np.ndarray:
    """K_LI (1, 5) of ``u̇_a = −k_s (u_a − g_v·[d_v, dθ] − g_h·u_h)``: with
    ``K_κ = −k_s g_h Ξ_h⁻¹``, ``K_LI = [−k_s g_v, k_s − K_κ Ξ_a, K_κ]``."""
    g_v = np.asarray(g_v, dtype=float).reshape(1, 2)
    g_h = np.asarray(g_h, dtype=float).reshape(1, 2)
    K_k = -k_s * g_h @ np.linalg.inv(np.asarray(Xi_h, dtype=float).reshape(2, 2))
    k_u = k_s - float((K_k @ np.asarray(Xi_a, dtype=float).reshape(2, 1))[0, 0])
    return np.hstack([-k_s * g_v, [[k_u]], K_k])


def K_LI_to_static(K_LI, Xi_a, Xi_h) -> tuple:
    """``(k_s, g_v (2,), g_h (2,))`` of a K_LI (the inverse of :func:`static_to_K_LI`)."""
    k = np.asarray(K_LI, dtype=float).reshape(5)
    k_s = float(k[2] + k[3:] @ np.asarray(Xi_a, dtype=float).reshape(2))
    k_h = k[3:] @ np.asarray(Xi_h, dtype=float).reshape(2, 2)
    return k_s, -k[:2] / k_s, -k_h / k_s


def policy_inversion(K_FI, K_h) -> tuple:
    """``(g_v, g_h)`` of the static law that reads the manipulator states back from the
    design-model human ``u_h = −K_h x`` and applies FISC: ``x̂_m = −K_hm⁻¹(u_h + K_hv x_v)``,
    ``u_a* = −K_FI,m x̂_m − K_FI,v x_v``."""
    K_FI = np.asarray(K_FI, dtype=float).reshape(1, 4)
    K_h = np.asarray(K_h, dtype=float).reshape(2, 4)
    inv = np.linalg.inv(K_h[:, :2])
    g_h = K_FI[:, :2] @ inv
    g_v = g_h @ K_h[:, 2:] - K_FI[:, 2:]
    return g_v.reshape(2), g_h.reshape(2)


def stability_radii(cs, params: VMParams, *, dt: float, human: HumanModel = PAPER_HUMAN) -> tuple:
    """``(design-model human, best-response human)``: the spectral radius of the sampled
    LISC loop of ``cs`` with ``u_h = −K_h x`` (the FI game's Nash human) and with the LQ
    best response to this LISC (on [x, u_a])."""
    sys = system_matrices(params)
    target = LISCTarget(K_FI=cs.K_FI, K_h=cs.K_h, Xi_a=cs.Xi_a, Xi_h=cs.Xi_h)
    _, M = sampled_loops(sys, cs.K_LI, target, dt, update=cs.lisc_update)
    r_design = float(np.abs(np.linalg.eigvals(M)).max())
    try:
        K_br = best_response_gain("LISC", cs, params, human)
    except DesignError:
        return r_design, float("inf")
    Mz, Nz = internal_model("LISC", cs, params, dt, discretize(sys.A, sys.B, dt))
    r_br = float(np.abs(np.linalg.eigvals(Mz - Nz @ K_br)).max())
    return r_design, r_br


@dataclasses.dataclass(frozen=True)
class LISCTaskDesign:
    """Result of :func:`design_lisc_task`.

    Attributes
    ----------
    K_LI : (1, 5) ndarray, ``u̇_a = −K_LI x_e``, x_e = [d_v, dθ, u_a, x_κ1, x_κ2]
    k_s : float, the integrator's speed (1/s); g_v : (2,), g_h : (2,) the static gains
    update : str, the sampled integrator the design was made (and must be run) with
    cohort : DesignCohort
    rmse_dm, rmse_dv : dict, condition → mean RMSE (m) over the design cohort's runs
    share_design : float, (NC − LISC)/(NC − FISC) of d_m on the design cohort
    dv_ratio : float, LISC's d_v RMSE over FISC's (≤ 1 is the constraint)
    radius_design_human, radius_best_response : float, spectral radii (:func:`stability_radii`)
    objective : float; iterations : int (SLSQP, all starts); evaluations : int (candidate
        runs through the cohort); optimizer_message : str; converged : bool (True, else
        DesignError);
    starts : tuple of float, the objective each converged start reached; elapsed_s : float
    """

    K_LI: np.ndarray
    k_s: float
    g_v: np.ndarray
    g_h: np.ndarray
    update: str
    cohort: DesignCohort
    rmse_dm: dict
    rmse_dv: dict
    share_design: float
    dv_ratio: float
    radius_design_human: float
    radius_best_response: float
    objective: float
    iterations: int
    evaluations: int
    optimizer_message: str
    converged: bool
    starts: tuple
    elapsed_s: float

    def to_dict(self) -> dict:
        return {"objective_kind": "task", "K_LI": self.K_LI.tolist(), "k_s": self.k_s,
                "g_v": self.g_v.tolist(), "g_h": self.g_h.tolist(), "update": self.update,
                "cohort": self.cohort.to_dict(), "rmse_dm": dict(self.rmse_dm),
                "rmse_dv": dict(self.rmse_dv), "share_design": self.share_design,
                "dv_ratio": self.dv_ratio, "radius_design_human": self.radius_design_human,
                "radius_best_response": self.radius_best_response,
                "max_radius": MAX_RADIUS, "objective": self.objective,
                "iterations": self.iterations, "evaluations": self.evaluations,
                "optimizer_message": self.optimizer_message, "converged": self.converged,
                "starts": list(self.starts), "elapsed_s": self.elapsed_s}


class _TaskProblem:
    """J(p), the d_v ratio and their central-difference gradients from one vectorised cohort
    run per point set (the point and its 2·5 neighbours), remembered for the last point so
    SLSQP's calls at one point cost one run; the stability radii need no run."""

    def __init__(self, cohort: LQCohort, base, *, params, dt, human, ref_dm, ref_dv, step):
        self.cohort, self.base, self.params, self.dt, self.human = cohort, base, params, dt, human
        self.ref_dm, self.ref_dv, self.step = ref_dm, ref_dv, step
        self.evaluations = 0
        self._key, self._val = None, None
        self._radii: dict = {}   # SLSQP asks for the margin and its Jacobian at one point

    def controller_set(self, p):
        K = static_to_K_LI(float(np.exp(p[0])), p[1:3], p[3:5], self.base.Xi_a, self.base.Xi_h)
        return dataclasses.replace(self.base, K_LI=K)

    def _points(self, p):
        n, h = len(p), self.step
        return [p] + [p + h * e for e in np.eye(n)] + [p - h * e for e in np.eye(n)]

    def _grad(self, v):
        n = (len(v) - 1) // 2
        return (v[1:n + 1] - v[n + 1:]) / (2 * self.step)

    def _batch(self, p):
        p = np.asarray(p, dtype=float)
        if self._key != p.tobytes():
            runs = self.cohort.run("LISC", [self.controller_set(q) for q in self._points(p)])
            self.evaluations += 2 * len(p) + 1
            dm = runs.rmse("d_m").mean(axis=(1, 2)) / self.ref_dm
            dv = runs.rmse("d_v").mean(axis=(1, 2)) / self.ref_dv
            # a candidate far outside the stable set diverges: a large finite value keeps
            # SLSQP's line search going back
            dm = np.where(np.isfinite(dm), np.minimum(dm, 1e3), 1e3)
            dv = np.where(np.isfinite(dv), np.minimum(dv, 1e3), 1e3)
            self._key, self._val = p.tobytes(), (dm, dv)
        return self._val

    def fun(self, p):
        return float(self._batch(p)[0][0])

    def jac(self, p):
        return self._grad(self._batch(p)[0])

    def dv_margin(self, p):
        return 1.0 - float(self._batch(p)[1][0])

    def dv_margin_jac(self, p):
        return -self._grad(self._batch(p)[1])

    def radii(self, p) -> np.ndarray:
        key = np.asarray(p, dtype=float).tobytes()
        r = self._radii.get(key)
        if r is None:
            if len(self._radii) > 256:
                self._radii.clear()
            r = self._radii[key] = np.asarray(stability_radii(
                self.controller_set(p), self.params, dt=self.dt, human=self.human))
        return r

    def radius_margin(self, p):
        return MAX_RADIUS - np.minimum(self.radii(p), 2.0)

    def radius_margin_jac(self, p):
        pts = self._points(np.asarray(p, dtype=float))
        r = np.array([np.minimum(self.radii(q), 2.0) for q in pts])
        n = len(p)
        return -((r[1:n + 1] - r[n + 1:]) / (2 * self.step)).T


def design_lisc_task(params: VMParams, base, *, cohort: DesignCohort = DesignCohort(),
                     update: str = "lag-free", dt: float = 0.04,
                     input_map: InputMap = InputMap(), human: HumanModel = PAPER_HUMAN,
                     k_s_starts=(20.0,), ftol: float = 1e-9, step: float = 2e-3,
                     maxiter: int = 100) -> LISCTaskDesign:
    """Design K_LI for the study's task (module docstring): minimise the design cohort's
    d_m RMSE under LISC relative to FISC's, with d_v no worse than FISC's and the sampled
    loop's spectral radius ≤ :data:`MAX_RADIUS`.

    Parameters
    ----------
    params : VMParams, the plant (the study's v)
    base : ControllerSet, the designed K_NC, K_FI, Ξ and the FI game's Nash K_h (its K_LI is
        ignored)
    cohort : DesignCohort
    update : one of :data:`~controllers.lisc.LISC_UPDATES`, the sampled integrator (the
        runtime then runs this one: the returned design records it)
    k_s_starts : tuple of float, the integrator speeds (1/s) SLSQP starts from, each with
        the policy-inversion gains (:func:`policy_inversion`)
    ftol, step : SLSQP's tolerance on J and the central-difference step in p

    Raises
    ------
    DesignError : no start converged, or the optimum violates the d_v or stability bound
    """
    if update not in LISC_UPDATES:
        raise ValueError(f"update: expected one of {LISC_UPDATES}, got {update!r}")
    t0 = time.perf_counter()
    base = dataclasses.replace(base, lisc_update=update)
    humans = draw_lq_humans(cohort.size, np.random.default_rng(cohort.seed))
    tracks = [make_track(TrackConfig(kind=k, duration=cohort.duration_s, v=params.v, dt=dt))
              for k in cohort.courses]
    lq = LQCohort(params, humans, tracks, dt=dt, human=human,
                  input_map=dataclasses.replace(input_map, deadzone=cohort.deadzone))
    ref = {c: lq.run(c, [base]) for c in ("NC", "FISC")}
    rmse_dm = {c: float(r.rmse("d_m").mean()) for c, r in ref.items()}
    rmse_dv = {c: float(r.rmse("d_v").mean()) for c, r in ref.items()}
    prob = _TaskProblem(lq, base, params=params, dt=dt, human=human,
                        ref_dm=rmse_dm["FISC"], ref_dv=rmse_dv["FISC"], step=step)
    g_v0, g_h0 = policy_inversion(base.K_FI, base.K_h)
    cons = [{"type": "ineq", "fun": prob.dv_margin, "jac": prob.dv_margin_jac},
            {"type": "ineq", "fun": prob.radius_margin, "jac": prob.radius_margin_jac}]
    bounds = [(np.log(K_S_RANGE[0]), np.log(K_S_RANGE[1]))] + [(-G_MAX, G_MAX)] * 4
    results = []
    for ks in k_s_starts:
        p0 = np.concatenate([[np.log(ks)], g_v0, g_h0])
        results.append(scipy.optimize.minimize(prob.fun, p0, jac=prob.jac, method="SLSQP",
                                               bounds=bounds, constraints=cons,
                                               options={"ftol": ftol, "maxiter": maxiter}))
    feasible = [r for r in results if r.success and prob.dv_margin(r.x) > -0.01
                and prob.radius_margin(r.x).min() > -1e-4]
    if not feasible:
        raise DesignError("LISC (task): SLSQP did not converge to a feasible design from any "
                          "start (" + "; ".join(f"{r.message} at J = {r.fun:.4g}"
                                                for r in results) + ")")
    best = min(feasible, key=lambda r: r.fun)
    cs = prob.controller_set(best.x)
    run = lq.run("LISC", [cs])
    rmse_dm["LISC"] = float(run.rmse("d_m").mean())
    rmse_dv["LISC"] = float(run.rmse("d_v").mean())
    dv_ratio = rmse_dv["LISC"] / rmse_dv["FISC"]
    r_d, r_b = stability_radii(cs, params, dt=dt, human=human)
    if max(r_d, r_b) > MAX_RADIUS:
        raise DesignError(f"LISC (task): the optimum's sampled loop has spectral radius "
                          f"{max(r_d, r_b):.4f} > {MAX_RADIUS}")
    if dv_ratio > 1.01:
        raise DesignError(f"LISC (task): the optimum's d_v RMSE is {dv_ratio:.3f} × FISC's "
                          f"(bound 1, within SLSQP's 1 % feasibility tolerance)")
    gap = rmse_dm["NC"] - rmse_dm["FISC"]
    k_s, g_v, g_h = float(np.exp(best.x[0])), best.x[1:3].copy(), best.x[3:5].copy()
    return LISCTaskDesign(
        K_LI=cs.K_LI, k_s=k_s, g_v=g_v, g_h=g_h, update=update, cohort=cohort,
        rmse_dm=rmse_dm, rmse_dv=rmse_dv,
        share_design=float((rmse_dm["NC"] - rmse_dm["LISC"]) / gap) if gap > 0 else float("nan"),
        dv_ratio=float(dv_ratio), radius_design_human=r_d, radius_best_response=r_b,
        objective=float(best.fun), iterations=int(sum(r.nit for r in results)),
        evaluations=int(prob.evaluations), optimizer_message=str(best.message), converged=True,
        starts=tuple(float(r.fun) for r in feasible), elapsed_s=time.perf_counter() - t0)
