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

from .allocation import allocate
from .config import StudyConfig
from .protocol import course
from .store import list_subjects, log_event
from .virtual_subject import SubjectTraits, VirtualSubject, draw_cohort

__all__ = ["PilotRun", "PilotResult", "run_pilot", "simulate_run",
           "run_pilot_db", "synthetic_answers"]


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
    # The allocation of `lisc serve` (one path): slot i, enrolment index i, the pilot seed.
    cfg = StudyConfig(seed=seed, run_s=duration)
    for i, traits in enumerate(cohort):
        _, order, labels, courses = allocate(cfg, i, i)
        pos = 0
        for c in order:
            for traj in courses[c]:
                loop = simulate_run(c, traj, cs, params, traits, track=tracks[traj])
                runs.append(PilotRun(i, pos, c, labels[c], traj, loop.rmse(),
                                     loop.samples))
                pos += 1
                if progress:
                    progress(len(runs), total)
    return PilotResult(n_subjects=n_subjects, runs=runs, elapsed_s=time.perf_counter() - t0)


def synthetic_answers(rmse_by_condition: dict, items, rng: np.random.Generator) -> dict:
    """A virtual subject's questionnaire: a documented toy model, not a claim about people.

    Each answer is ``round(9.5 − 30·RMSE + N(0, 1))`` clipped to the item's range, with
    RMSE the subject's mean over that condition's two runs: better tracking, better ratings.
    """
    out = {}
    for c, r in rmse_by_condition.items():
        out[c] = {it.id: int(np.clip(round(9.5 - 30.0 * r + rng.normal(0, 1.0)), it.min, it.max))
                  for it in items}
    return out


def run_pilot_db(*, store, study, n_subjects: int, seed: int = 0, writer=None,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Run ``n_subjects`` virtual subjects through the real protocol into the database.

    Every step goes through :class:`study.protocol.Protocol` and the samples through the
    sample writer, exactly as for a person; returns ``{"subjects": [...], "elapsed_s"}``.
    """
    from .service import enrol
    from .writer import SampleWriter
    if n_subjects < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n_subjects}")
    t0 = time.perf_counter()
    own_writer = writer is None
    writer = writer or SampleWriter(store.path)
    cfg, cs, params, proto = study.config, study.controllers, study.params, study.protocol
    rng = np.random.default_rng(seed)
    cohort = draw_cohort(n_subjects, rng)
    tracks = {k: course("run", k, cfg, params.v) for k in cfg.trajectories}
    fam = course("familiarisation", None, cfg, params.v)
    existing = len(list_subjects(store=store, study_id=study.id))
    total = n_subjects * (1 + len(cfg.conditions) * len(cfg.trajectories))
    done, codes = 0, []
    for i, traits in enumerate(cohort):
        subj = enrol(store=store, study=study, code=f"V{existing + i + 1:03d}")
        sid = subj["id"]
        # marks the data as synthetic: the report and the export say so
        log_event(store=store, kind="virtual_subject", study_id=study.id, subject_id=sid,
                  detail={"source": "lisc pilot", "seed": seed, "index": i})
        codes.append(subj["code"])
        proto.consent(sid)
        proto.instructions_done(sid)
        rmse = {}
        while True:
            step = proto.current(sid)
            if step.kind in ("familiarisation", "run"):
                run, step = proto.start_run(sid)
                cond = step.condition or "NC"
                track = fam if step.kind == "familiarisation" else tracks[step.trajectory]
                loop = simulate_run(cond, step.trajectory, cs, params, traits, track=track)
                writer.submit(run["id"], loop.samples)
                proto.complete_run(run["id"], rmse=loop.rmse(), n_samples=track.n_ticks)
                if step.kind == "run":
                    rmse.setdefault(cond, []).append(loop.rmse())
                done += 1
                if progress:
                    progress(done, total)
            elif step.kind == "questionnaire":
                ans = synthetic_answers({step.condition: float(np.mean(rmse[step.condition]))},
                                        cfg.items, rng)[step.condition]
                proto.submit_questionnaire(sid, ans, notes="(virtual subject)")
            elif step.kind == "final":
                proto.submit_final(sid, "(virtual subject)")
            else:
                break
    if own_writer:
        writer.close()
    else:
        writer.flush()
    return {"subjects": codes, "elapsed_s": time.perf_counter() - t0}
