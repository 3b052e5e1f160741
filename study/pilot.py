"""A whole study in silico: counterbalanced orders, blinded labels, both trajectory types
per condition, virtual subjects in every run (``lisc pilot``)."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from controllers import ControllerSet, VMParams
from controllers.human_input import InputMap
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.references import TRAJECTORY_TYPES, TrackConfig, make_track
from controllers.runtime import CONDITIONS, make_controller

from .blinding import assign_labels
from .latin_square import williams_design
from .virtual_subject import SubjectTraits, VirtualSubject, draw_cohort

__all__ = ["PilotRun", "PilotResult", "run_pilot", "simulate_run", "subject_plan"]


@dataclasses.dataclass(frozen=True)
class PilotRun:
    subject: int
    position: int          # 0..5 in the subject's sequence of runs
    condition: str
    label: str
    trajectory: str
    rmse: float
    samples: np.ndarray     # (n_ticks, len(COLUMNS))


@dataclasses.dataclass(frozen=True)
class PilotResult:
    n_subjects: int
    runs: list
    elapsed_s: float

    def subject_rmse(self) -> dict:
        """Per condition, each subject's RMSE averaged over the two runs (SPEC §5)."""
        out = {c: [] for c in CONDITIONS}
        for s in range(self.n_subjects):
            for c in CONDITIONS:
                v = [r.rmse for r in self.runs if r.subject == s and r.condition == c]
                out[c].append(float(np.mean(v)))
        return out

    def table(self) -> dict:
        per = self.subject_rmse()
        return {c: {"rmse_mean": float(np.mean(v)),
                    "rmse_sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0}
                for c, v in per.items()}


def subject_plan(i: int, rng: np.random.Generator) -> dict:
    """Subject i's order (Williams sequence i mod 6), labels and trajectory orders."""
    seq = williams_design(len(CONDITIONS))[i % 6]
    order = [CONDITIONS[j] for j in seq]
    labels = assign_labels(CONDITIONS, rng)
    traj = {c: list(rng.permutation(TRAJECTORY_TYPES)) for c in CONDITIONS}
    return {"order": order, "labels": labels, "trajectories": traj}


def simulate_run(condition: str, trajectory: str, cs: ControllerSet, params: VMParams,
                 traits: SubjectTraits, *, duration: float = 100.0, dt: float = 0.04,
                 input_map: InputMap = InputMap(), track=None) -> ClosedLoop:
    """One headless run driven by a virtual subject; returns the finished loop."""
    track = track if track is not None else make_track(
        TrackConfig(kind=trajectory, duration=duration, v=params.v, dt=dt))
    loop = ClosedLoop(track, make_controller(condition, cs), Plant.make(params, dt), input_map)
    vs = VirtualSubject(traits, condition, cs, params, input_map=input_map, dt=dt)
    while not loop.done:
        loop.tick(vs.act(loop.x, loop.u_a))
    return loop


def run_pilot(n_subjects: int, cs: ControllerSet, params: VMParams, *, seed: int = 0,
              duration: float = 100.0, progress: Callable[[int, int], None] | None = None
              ) -> PilotResult:
    """Run ``n_subjects`` virtual subjects through the protocol's six runs each."""
    if n_subjects < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n_subjects}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    cohort = draw_cohort(n_subjects, rng)
    tracks = {k: make_track(TrackConfig(kind=k, duration=duration, v=params.v))
              for k in TRAJECTORY_TYPES}
    runs = []
    total = n_subjects * len(CONDITIONS) * len(TRAJECTORY_TYPES)
    for i, traits in enumerate(cohort):
        plan = subject_plan(i, rng)
        pos = 0
        for c in plan["order"]:
            for traj in plan["trajectories"][c]:
                loop = simulate_run(c, traj, cs, params, traits, track=tracks[traj])
                runs.append(PilotRun(i, pos, c, plan["labels"][c], traj, loop.rmse(),
                                     loop.samples))
                pos += 1
                if progress:
                    progress(len(runs), total)
    return PilotResult(n_subjects=n_subjects, runs=runs, elapsed_s=time.perf_counter() - t0)
