"""A whole study in silico: counterbalanced orders, blinded labels, both trajectory types
per condition, virtual subjects in every run (``lisc pilot``)."""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np

from controllers import ControllerSet, VMParams
from controllers.human_input import InputMap
from controllers.loop import COLUMNS, ClosedLoop
from controllers.plant import Plant
from controllers.references import TRAJECTORY_TYPES, TrackConfig, make_track
from controllers.runtime import CONDITIONS, make_controller

from study.protocol.allocation import allocate
from study.protocol.config import StudyConfig
from study.protocol.steps import course
from study.protocol.runs import RunQuality, RunStatus, StepKind, end_run, judge_end
from study.storage import list_subjects, log_event
from study.simulation.virtual_subject import SubjectTraits, VirtualSubject, draw_cohort, draw_lq_cohort

__all__ = ["PilotRun", "PilotResult", "run_pilot", "simulate_run",
           "run_pilot_db", "QuestionnaireModel", "QUESTIONNAIRE", "run_effort",
           "PilotFaults"]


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
                 input_map: InputMap = InputMap(), track=None,
                 run_index: int | None = None, stale: tuple | None = None) -> ClosedLoop:
    """One headless run driven by a virtual subject; returns the finished loop.
    ``run_index`` (the subject's how-many-th run) gives the run its own noise stream and
    sets learning and fatigue; ``stale=(k0, k1)`` makes the input of ticks k0..k1−1 stale
    (a frozen page: the loop records zero input and the stale flag)."""
    track = track if track is not None else make_track(
        TrackConfig(kind=trajectory, duration=duration, v=params.v, dt=dt))
    loop = ClosedLoop(track, make_controller(condition, cs), Plant.make(params, dt), input_map)
    vs = VirtualSubject(traits, condition, cs, params, input_map=input_map, dt=dt,
                        run_index=run_index)
    k0, k1 = stale if stale is not None else (-1, -1)
    while not loop.done:
        ax = vs.act(loop.x, loop.u_a)
        loop.tick(ax, stale=k0 <= loop.k < k1)   # stale input: recorded as zero
    return loop


def run_pilot(n_subjects: int, cs: ControllerSet, params: VMParams, *, seed: int = 0,
              duration: float = 100.0, progress: Callable[[int, int], None] | None = None,
              cohort: str = "calibrated") -> PilotResult:
    """Run ``n_subjects`` virtual subjects through the protocol's six runs each."""
    if n_subjects < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n_subjects}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    if cohort not in ("calibrated", "lq"):
        raise ValueError(f"cohort: expected 'calibrated' or 'lq', got {cohort!r}")
    cohort = (draw_cohort if cohort == "calibrated" else draw_lq_cohort)(n_subjects, rng)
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
                loop = simulate_run(c, traj, cs, params, traits, track=tracks[traj],
                                    run_index=pos + 1)
                runs.append(PilotRun(i, pos, c, labels[c], traj, loop.rmse(),
                                     loop.samples))
                pos += 1
                if progress:
                    progress(len(runs), total)
    return PilotResult(n_subjects=n_subjects, runs=runs, elapsed_s=time.perf_counter() - t0)


@dataclasses.dataclass(frozen=True)
class QuestionnaireModel:
    """A virtual subject's answers, item by item (docs/virtual-subjects.md).

    Each answer is ``round(m + sd·(w_b·b + w_p·z_perf + w_s·z_support + w_e·ε))`` clipped to
    the scale, with b the subject's own leniency (one draw per subject, for every item),
    z_perf = (0.502 − RMSE)/0.264 their performance in the condition, z_support =
    (E_NC − E)/sd_E how much less they had to steer than a subject with NC typically does
    (E: the mean absolute arm rates), ε a fresh draw per answer. Under NC the z terms are
    about standard normal, so with w_b² + w_p² + w_s² + w_e² = 1 the NC answers have the
    paper's NC mean m and SD sd (calibrated there; FISC and LISC follow). Q1 (own
    performance) leans on performance, Q2/Q3 (the support) on the support's help.
    """

    items: tuple = (("Q1", 4.94, 2.21, 0.40, 0.75, 0.25),
                    ("Q2", 4.00, 2.10, 0.45, 0.35, 0.70),
                    ("Q3", 3.50, 2.28, 0.40, 0.45, 0.70))
    rmse_ref: tuple = (0.502, 0.264)        # the paper's NC RMSE mean, SD (m)
    effort_ref: tuple = (0.0, 1.0)          # NC effort mean, SD (fitted, set below)

    def weights(self, item_id: str):
        for it in self.items:
            if it[0] == item_id:
                m, sd, wb, wp, ws = it[1:]
                we = math.sqrt(max(0.0, 1 - wb * wb - wp * wp - ws * ws))
                return m, sd, wb, wp, ws, we
        return 5.0, 2.0, 0.4, 0.5, 0.5, math.sqrt(1 - 0.66)

    def answers(self, items, *, rmse: float, effort: float, leniency: float,
                rng: np.random.Generator) -> dict:
        z_perf = (self.rmse_ref[0] - rmse) / self.rmse_ref[1]
        z_sup = (self.effort_ref[0] - effort) / self.effort_ref[1]
        out = {}
        for it in items:
            m, sd, wb, wp, ws, we = self.weights(it.id)
            v = m + sd * (wb * leniency + wp * z_perf + ws * z_sup + we * rng.normal())
            out[it.id] = int(np.clip(round(v), it.min, it.max))
        return out


def run_effort(samples) -> float:
    """The human's steering effort in a run: mean |ȧ| + mean |α̇| (m/s, rad/s)."""
    from controllers.loop import COLUMNS
    a, b = COLUMNS.index("uh_a"), COLUMNS.index("uh_alpha")
    return float(np.mean(np.abs(samples[:, a])) + np.mean(np.abs(samples[:, b])))


#: fitted by bench/calibrate_cohort.py on NC runs of the calibrated cohort
QUESTIONNAIRE = QuestionnaireModel(effort_ref=(0.0669, 0.0401))


STALE, PAUSED = COLUMNS.index("stale"), COLUMNS.index("paused")


@dataclasses.dataclass(frozen=True)
class PilotFaults:
    """How often a pilot's trial runs go wrong, so the data-quality paths run end to end:
    ``interrupt`` (cut at a random point, recorded 'interrupted' with its samples, then
    repeated), ``pause`` (a pause of 2–10 s inside the run: the audit events, the flag on
    the first sample after it, the run's paused time) and ``stale`` (a stretch of stale
    input of 0.5–5 % of the run; above the study's max_stale_fraction the run is
    'invalid' and repeated). Each a probability per trial attempt."""

    interrupt: float = 0.0
    pause: float = 0.0
    stale: float = 0.0

    def __post_init__(self):
        for k in ("interrupt", "pause", "stale"):
            v = getattr(self, k)
            if not 0 <= v <= 1:
                raise ValueError(f"{k}: expected a probability in [0, 1], got {v}")


def run_pilot_db(*, store, study, n_subjects: int, seed: int = 0, writer=None,
                 progress: Callable[[int, int], None] | None = None,
                 faults: PilotFaults = PilotFaults()) -> dict:
    """Run ``n_subjects`` virtual subjects through the real protocol into the database.

    Every step goes through :class:`study.protocol.steps.Protocol` and the samples through the
    sample writer, exactly as for a person; ``faults`` make some runs fail as real ones do.
    Returns ``{"subjects": [...], "elapsed_s", "faults": counts}``.
    """
    from study.protocol.service import enrol
    from study.storage.writer import SampleWriter
    if n_subjects < 1:
        raise ValueError(f"subjects: expected ≥ 1, got {n_subjects}")
    t0 = time.perf_counter()
    own_writer = writer is None
    writer = writer or SampleWriter(store.db)
    cfg, cs, params, proto = study.config, study.controllers, study.params, study.protocol
    rng = np.random.default_rng(seed)
    cohort = draw_cohort(n_subjects, rng)
    tracks = {k: course(StepKind.RUN, k, cfg, params.v) for k in cfg.trajectories}
    fam = course(StepKind.FAMILIARISATION, None, cfg, params.v)
    existing = len(list_subjects(store=store, study_id=study.id))
    total = n_subjects * (1 + len(cfg.conditions) * len(cfg.trajectories))
    done, codes = 0, []
    counts = {"interrupted": 0, "paused": 0, "invalid": 0, "stale_complete": 0}
    for i, traits in enumerate(cohort):
        subj = enrol(store=store, study=study, code=f"V{existing + i + 1:03d}")
        sid = subj.id
        # marks the data as synthetic: the report and the export say so
        log_event(store=store, kind="virtual_subject", study_id=study.id, subject_id=sid,
                  detail={"source": "lisc pilot", "seed": seed, "index": i,
                          **{f"trait_{k}": v for k, v in dataclasses.asdict(traits).items()}})
        leniency = float(rng.normal())
        n_run = 0
        effort = {}
        codes.append(subj.code)
        proto.consent(sid)
        proto.instructions_done(sid)
        rmse = {}
        while True:
            step = proto.current(sid)
            if step.drives:
                run, step = proto.start_run(sid)
                cond = step.controller
                trial = step.kind == StepKind.RUN
                track = tracks[step.trajectory] if trial else fam
                n = track.n_ticks
                stale = None
                if trial and rng.random() < faults.stale:
                    k0 = int(rng.integers(0, n // 2))
                    stale = (k0, k0 + max(1, int(n * rng.uniform(0.005, 0.05))))
                loop = simulate_run(cond, step.trajectory, cs, params, traits, track=track,
                                    run_index=n_run, stale=stale)
                n_run += 1
                if trial and rng.random() < faults.interrupt:
                    cut = int(rng.integers(n // 10, n - 1))
                    writer.submit(run.id, loop.samples[:cut])
                    writer.flush()
                    end_run(proto, judge_end(
                        run.id, RunStatus.INTERRUPTED, step_kind=step.kind,
                        samples_done=False, n_samples=cut, rmse=None,
                        quality=RunQuality(stale_samples=int(loop.samples[:cut, STALE].sum())),
                        max_stale_fraction=cfg.max_stale_fraction,
                        reason="(pilot) simulated crash"))
                    counts["interrupted"] += 1
                    continue                      # the subject repeats the run
                paused_s = 0.0
                if trial and rng.random() < faults.pause:
                    kp = int(rng.integers(1, n - 1))
                    paused_s = float(rng.uniform(2, 10))
                    loop.samples[kp, PAUSED] = 1.0    # the first sample after the resume
                    for kind, reason in (("run_paused", "input"), ("run_resumed", "input")):
                        log_event(store=store, kind=kind, subject_id=sid, run_id=run.id,
                                  detail={"reason": reason, "k": kp, "pilot": True})
                    counts["paused"] += 1
                writer.submit(run.id, loop.samples)
                outcome = judge_end(
                    run.id, RunStatus.COMPLETE, step_kind=step.kind, samples_done=True,
                    n_samples=n, rmse=loop.rmse(),
                    quality=RunQuality(stale_samples=int(loop.samples[:, STALE].sum()),
                                       paused_s=round(paused_s, 3)),
                    max_stale_fraction=cfg.max_stale_fraction)
                if outcome.status != RunStatus.COMPLETE:
                    writer.flush()                # its samples are in before its end
                end_run(proto, outcome)
                if outcome.status == RunStatus.INVALID:
                    counts["invalid"] += 1
                    continue                      # repeated, as for a person
                if stale is not None:
                    counts["stale_complete"] += 1
                if trial:
                    rmse.setdefault(cond, []).append(loop.rmse())
                    effort.setdefault(cond, []).append(run_effort(loop.samples))
                done += 1
                if progress:
                    progress(done, total)
            elif step.kind == StepKind.QUESTIONNAIRE:
                ans = QUESTIONNAIRE.answers(
                    cfg.items, rmse=float(np.mean(rmse[step.condition])),
                    effort=float(np.mean(effort[step.condition])), leniency=leniency, rng=rng)
                proto.submit_questionnaire(sid, ans, notes="(virtual subject)")
            elif step.kind == StepKind.FINAL:
                proto.submit_final(sid, "(virtual subject)")
            else:
                break
    if own_writer:
        writer.close()
    else:
        writer.flush()
    return {"subjects": codes, "elapsed_s": time.perf_counter() - t0, "faults": counts}
