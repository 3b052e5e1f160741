"""The four design steps of the paper ("Design Problem and the Solution Steps") plus NC, as
one call, and the controller sets the study runs (SPEC §3)."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from .cooperation import XI_METHODS, CooperationState, cooperation_state, reconstruction_error
from .fisc import FISCDesign, design_fisc
from .game import GlobalCost, HumanModel, PAPER_GLOBAL_COST, PAPER_HUMAN, published_fi_nash
from .lisc import LISC_UPDATES, LISCDesign, LISCTarget, design_lisc
from .lisc_task import DesignCohort, LISCTaskDesign, design_lisc_task
from .model import PAPER_PARAMS, VMParams, system_matrices
from .nc import design_nc
from .npdg import (NPDGResult, closed_loop_trajectory, csme, differential_distance,
                   estimate_gains, identify_npdg)
from .published import PUBLISHED

__all__ = ["ControllerSet", "Design", "run_design", "published_controller_set",
           "IDENT_X0S", "IDENT_HORIZON", "LISC_OBJECTIVES"]

#: How step 4 chooses K_LI: ``task`` for a study, ``mismatch`` (eq. optim_varga_k) to reproduce.
LISC_OBJECTIVES = ("task", "mismatch")

#: Identification runs of step 2: one 10 s run per state from 0.1 in that state.
IDENT_X0S = tuple(tuple(0.1 * float(i == j) for j in range(4)) for i in range(4))
IDENT_HORIZON = 10.0


@dataclasses.dataclass(frozen=True)
class ControllerSet:
    """The gains the study's three conditions run with (SPEC §3).

    ``source`` is ``"designed"`` (this pipeline) or ``"published"`` (the paper's constants).
    ``K_h`` is the human model's Nash gain against FISC (for virtual subjects).
    ``lisc_update`` is the sampled form of LISC's integrator the gains were designed for
    (:data:`controllers.lisc.LISC_UPDATES`; a file without it: ``"lagged"``).
    """

    source: str
    v: float
    K_NC: np.ndarray   # (1, 2) on [d_v, dθ]
    K_FI: np.ndarray   # (1, 4) on x
    Xi_a: np.ndarray   # (2, 1)
    Xi_h: np.ndarray   # (2, 2)
    K_LI: np.ndarray   # (1, 5) on [d_v, dθ, u_a, x_κ]
    K_h: np.ndarray    # (2, 4)
    lisc_update: str = "lagged"
    #: how LISC's gains were made (objective, design cohort), for the report
    lisc_note: str = ""

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerSet":
        shapes = {"K_NC": (1, 2), "K_FI": (1, 4), "Xi_a": (2, 1), "Xi_h": (2, 2),
                  "K_LI": (1, 5), "K_h": (2, 4)}
        if not isinstance(d, dict):
            raise ValueError("controllers: expected an object")
        missing = [k for k in ("source", "v", *shapes) if k not in d]
        if missing:
            raise ValueError(f"controllers: missing field(s) {missing}")
        out = {}
        for k, shp in shapes.items():
            try:
                arr = np.array(d[k], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"controllers.{k}: expected a numeric matrix") from None
            if arr.shape != shp or not np.all(np.isfinite(arr)):
                raise ValueError(f"controllers.{k}: expected a finite {shp} matrix, "
                                 f"found shape {arr.shape}")
            out[k] = arr
        if d["source"] not in ("designed", "published"):
            raise ValueError(f"controllers.source: expected 'designed' or 'published', "
                             f"got {d['source']!r}")
        try:
            v = float(d["v"])
        except (TypeError, ValueError):
            raise ValueError("controllers.v: expected a number") from None
        update = d.get("lisc_update", "lagged")
        if update not in LISC_UPDATES:
            raise ValueError(f"controllers.lisc_update: expected one of {list(LISC_UPDATES)}, "
                             f"got {update!r}")
        note = d.get("lisc_note", "")
        if not isinstance(note, str):
            raise ValueError("controllers.lisc_note: expected a string")
        return cls(source=d["source"], v=v, lisc_update=update, lisc_note=note, **out)


def published_controller_set(params: VMParams = PAPER_PARAMS) -> ControllerSet:
    """The paper's printed gains (K_NC, K_FI, Ξ, K_LI); K_h is the Nash human against the
    printed Q_a_FI (the printed K_FI itself is not a Nash gain, SPEC erratum 5)."""
    sys = system_matrices(params)
    nash = published_fi_nash(sys)
    return ControllerSet(source="published", v=params.v, K_NC=np.array(PUBLISHED.K_NC),
                         K_FI=np.array(PUBLISHED.K_FI), Xi_a=np.array(PUBLISHED.Xi_a),
                         Xi_h=np.array(PUBLISHED.Xi_h), K_LI=np.array(PUBLISHED.K_LI),
                         K_h=nash.K[1], lisc_note="the paper's printed K_LI, lagged integrator")


@dataclasses.dataclass(frozen=True)
class Design:
    """Everything :func:`run_design` computed, with the time each step took (s)."""

    params: VMParams
    human: HumanModel
    cost: GlobalCost
    K_NC: np.ndarray
    fisc: FISCDesign
    npdg: NPDGResult
    npdg_max_sigma: float
    npdg_max_dx: float
    npdg_csme: float
    coop: CooperationState
    lisc: LISCDesign
    timings: dict
    #: relative RMS error of [d_m, dα] from Ξ u along the FISC Nash closed loop, per method
    xi_errors: dict = dataclasses.field(default_factory=dict)
    #: LISC designed for the task (``lisc_objective = "task"``); its K_LI is the one run.
    #: The mismatch design (``lisc``) is always computed, for reproduction and comparison.
    lisc_task: LISCTaskDesign | None = None

    @property
    def lisc_objective(self) -> str:
        return "mismatch" if self.lisc_task is None else "task"

    @property
    def lisc_note(self) -> str:
        if self.lisc_task is None:
            return (f"LISC objective mismatch (u_a of FISC from x0 ~ N(0, I), rho = "
                    f"{self.lisc.rho:g}), lagged integrator")
        t, c = self.lisc_task, self.lisc_task.cohort
        return (f"LISC objective task (d_m RMSE on the courses {', '.join(c.courses)}, "
                f"{c.duration_s:g} s, over {c.size} LQ humans of seed {c.seed}, d_v no worse "
                f"than FISC's), {t.update} integrator")

    @property
    def controllers(self) -> ControllerSet:
        t = self.lisc_task
        return ControllerSet(source="designed", v=self.params.v, K_NC=self.K_NC,
                             K_FI=self.fisc.K_a, Xi_a=self.coop.Xi_a, Xi_h=self.coop.Xi_h,
                             K_LI=self.lisc.K_LI if t is None else t.K_LI, K_h=self.fisc.K_h,
                             lisc_update="lagged" if t is None else t.update,
                             lisc_note=self.lisc_note)

    def to_dict(self) -> dict:
        """A JSON-ready dict with every matrix, the parameters and the solver figures."""
        def arr(a):
            a = np.asarray(a)
            if np.iscomplexobj(a):
                return {"re": a.real.tolist(), "im": a.imag.tolist()}
            return a.tolist()
        f, n, c, li = self.fisc, self.npdg, self.coop, self.lisc
        return {
            "params": self.params.to_dict(),
            "human": {"Q_h": arr(self.human.Q), "R_hh": arr(self.human.R_hh),
                      "R_ha": arr(self.human.R_ha)},
            "global_cost": {"Q_g": arr(self.cost.Q), "R_g": arr(self.cost.R)},
            "nc": {"K_NC": arr(self.K_NC)},
            "fisc": {"theta": arr(f.theta), "Q_a": arr(f.Q_a), "R_a": arr(f.R_a),
                     "K_a": arr(f.K_a), "K_h": arr(f.K_h), "P_a": arr(f.P_a),
                     "P_h": arr(f.P_h), "J_g": f.J_g, "J_g0": f.J_g0,
                     "sqp_iterations": f.iterations, "nash_solves": f.nash_solves,
                     "equilibrium_jumps": f.equilibrium_jumps, "sqp_message": f.sqp_message},
            "npdg": {"Q_p": arr(n.Q_p), "R_p": arr(n.R_p), "P_p": arr(n.P_care),
                     "beta": n.beta, "delta": n.delta, "K_p": arr(n.K_p),
                     "gain_error": n.gain_error, "lemma_bound": n.lemma_bound,
                     "constraint_f": list(n.constraint_f),
                     "constraint_f_ok": n.constraint_f_ok, "solver_status": n.solver_status,
                     "solver_warnings": list(n.solver_warnings),
                     "max_sigma": self.npdg_max_sigma, "max_dx": self.npdg_max_dx,
                     "csme": self.npdg_csme,
                     "identification": {"x0s": [list(x) for x in IDENT_X0S],
                                        "horizon_s": IDENT_HORIZON, "dt_s": 0.04}},
            "cooperation": {"Xi_a": arr(c.Xi_a), "Xi_h": arr(c.Xi_h), "rows": list(c.rows),
                            "method": c.method,
                            "reconstruction_error": dict(self.xi_errors),
                            "reconstruction_error_note": (
                                "relative RMS error of [d_m, dα] from Ξ·u along the FISC "
                                "Nash closed loop, x0 ~ N(0, I), infinite horizon; Ξ = 0 "
                                "gives 1")},
            "lisc": {"K_LI": arr(li.K_LI), "Q_LI": arr(li.Q_LI), "R_LI": arr(li.R_LI),
                     "K_c": arr(li.K_c), "K_z": arr(li.K_z), "mismatch": li.mismatch,
                     "mismatch_abs": li.mismatch_abs,
                     "mismatch_note": f"relative L2 mismatch of u_a to FISC on the loops as "
                                      f"sampled at {li.dt:g} s (the runtime)",
                     "mismatch_continuous": li.mismatch_continuous,
                     "objective": li.objective, "rho": li.rho, "dt": li.dt,
                     "closed_loop_eigs": arr(li.closed_loop_eigs),
                     "sampled_eigs": arr(li.sampled_eigs),
                     "iterations": li.iterations, "converged": li.converged,
                     "optimizer_message": li.optimizer_message,
                     "starts": list(li.starts)},
            "lisc_objective": self.lisc_objective,
            "lisc_task": None if self.lisc_task is None else self.lisc_task.to_dict(),
            "controllers": self.controllers.to_dict(),
            "timings_s": dict(self.timings),
        }


def run_design(params: VMParams = PAPER_PARAMS, *, human: HumanModel = PAPER_HUMAN,
               cost: GlobalCost = PAPER_GLOBAL_COST, xi_method: str = "paper",
               lisc_rho: float = 1e-4, lisc_objective: str = "mismatch",
               lisc_cohort: DesignCohort = DesignCohort(), lisc_update: str = "lag-free",
               progress: Callable[[str], None] | None = None) -> Design:
    """NC, then steps 1–4: FISC (eq. optim_flad), NPDG (eq. optim_find_pot_games), the
    cooperation state (eq. coop_state_B), LISC (eq. optim_varga_k).

    Step 2 identifies K̂ by least squares from noise-free FISC closed-loop runs
    (:data:`IDENT_X0S`, 10 s at 25 Hz) and solves the exact LMI; step 3 uses the Riccati
    solution of the identified (Q_p, R_p) by ``xi_method`` (one of
    :data:`controllers.cooperation.XI_METHODS`; least-squares along the FISC Nash closed
    loop). ``lisc_rho`` is LISC's gain regulariser ρ (:func:`controllers.lisc.design_lisc`).
    ``lisc_objective`` is ``"mismatch"`` (eq. optim_varga_k, for reproduction: the default
    here) or ``"task"`` (:func:`controllers.lisc_task.design_lisc_task` on ``lisc_cohort``
    with the ``lisc_update`` integrator; ``lisc design``'s default, for studies), run after
    the mismatch design, which is kept beside it. ``progress`` is called with each step's
    name.
    """
    if lisc_objective not in LISC_OBJECTIVES:
        raise ValueError(f"lisc_objective: expected one of {list(LISC_OBJECTIVES)}, got "
                         f"{lisc_objective!r}")
    if xi_method not in XI_METHODS:
        raise ValueError(f"xi_method: expected one of {list(XI_METHODS)}, got {xi_method!r}")
    say = progress or (lambda s: None)
    sys = system_matrices(params)
    timings = {}

    def timed(name, fn):
        say(name)
        t0 = time.perf_counter()
        out = fn()
        timings[name] = time.perf_counter() - t0
        return out

    K_NC = timed("nc", lambda: design_nc(params).K)
    fisc = timed("fisc", lambda: design_fisc(sys, human=human, cost=cost))

    def step_npdg():
        K = np.vstack([fisc.K_a, fisc.K_h])
        A_cl = sys.A - sys.B @ K
        t = np.arange(0.0, IDENT_HORIZON + 1e-12, 0.04)
        X = np.vstack([closed_loop_trajectory(A_cl, x0, t) for x0 in IDENT_X0S])
        U = -X @ K.T
        K_hat = estimate_gains(X, U)
        x_max = float(np.linalg.norm(X, axis=1).max())
        res = identify_npdg(sys.A, [sys.B_a, sys.B_h], K_hat, [fisc.P_a, fisc.P_h],
                            [fisc.R_aa, human.R_hh], x_max=x_max,
                            exact=True)
        sig = differential_distance(X, U, [sys.B_a, sys.B_h], [fisc.P_a, fisc.P_h],
                                    [fisc.R_aa, human.R_hh],
                                    res.P_care, res.R_p)
        A_p = sys.A - sys.B @ res.K_p
        Xp = np.vstack([closed_loop_trajectory(A_p, x0, t) for x0 in IDENT_X0S])
        return res, float(sig.max()), float(np.linalg.norm(Xp - X, axis=1).max()), \
            csme(A_cl, A_p)

    npdg, max_sig, max_dx, E = timed("npdg", step_npdg)
    K_nash = np.vstack([fisc.K_a, fisc.K_h])

    def step_coop():
        every = {m: cooperation_state(sys.A, sys.B, npdg.P_care, npdg.Q_p, method=m, K=K_nash)
                 for m in XI_METHODS}
        errors = {m: reconstruction_error(sys.A, sys.B, K_nash,
                                          np.hstack([c.Xi_a, c.Xi_h])) for m, c in every.items()}
        return every[xi_method], errors
    coop, xi_errors = timed("cooperation", step_coop)
    lisc = timed("lisc", lambda: design_lisc(sys, LISCTarget.of(fisc, coop), rho=lisc_rho))
    design = Design(params=params, human=human, cost=cost, K_NC=K_NC, fisc=fisc, npdg=npdg,
                    npdg_max_sigma=max_sig, npdg_max_dx=max_dx, npdg_csme=E, coop=coop,
                    lisc=lisc, timings=timings, xi_errors=xi_errors)
    if lisc_objective == "task":
        task = timed("lisc_task", lambda: design_lisc_task(
            params, design.controllers, cohort=lisc_cohort, update=lisc_update, human=human))
        design = dataclasses.replace(design, lisc_task=task)
    return design
