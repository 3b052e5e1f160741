"""The analysis of a study database: which data count, the tables and the decisions."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from study.analysis import statistics as stt
from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.hypotheses import TestFamily, families_of
from study.protocol.steps import steps
from study.protocol.service import LoadedStudy, load_study
from study.analysis.tables import runs_frame

__all__ = ["collect", "CollectedStudy", "CollectedSubject", "Exclusion",
           "analyze", "Analysis", "OutcomeResult", "FamilyResult", "AnalysisError",
           "data_quality", "DataQuality", "NotCounted"]


class AnalysisError(ValueError):
    """The database has no study, or too few complete subjects to test."""


@dataclasses.dataclass(frozen=True)
class Exclusion:
    """A subject who enters no test (or only some): what they lack and the step they
    reached."""
    subject: str
    missing: tuple[str, ...]
    at_step: str | None = None

    def text(self) -> str:
        """Why, in words: ``withdrawn at the run step: felt unwell`` or ``missing NC runs,
        FISC answers (at the questionnaire step)``."""
        at = self.at_step
        if self.missing and self.missing[0].startswith("withdrawn ("):
            reason = self.missing[0][len("withdrawn ("):-1]
            return f"withdrawn{f' at the {at} step' if at else ''}: {reason}"
        return f"missing {', '.join(self.missing)}" + (f" (at the {at} step)" if at else "")

    def to_dict(self) -> dict:
        return {"subject": self.subject, "missing": list(self.missing), "at_step": self.at_step}


@dataclasses.dataclass(frozen=True)
class CollectedSubject:
    """One subject as the analysis sees them: their allocation, RMSE per condition (m; the
    mean of the latest counted run of each trajectory), answers per condition (item id →
    0–10), and what they lack."""
    code: str
    idx: int
    sequence_index: int
    order: tuple[str, ...]
    labels: dict
    trajectories: dict
    rmse: dict                   # condition -> m, only conditions with every trajectory
    answers: dict                # condition -> {item id: answer}
    withdrawn: bool
    rmse_complete: bool          # an RMSE for every condition, not withdrawn: RMSE tests
    questionnaire_complete: bool  # answers for every condition, not withdrawn: item tests
    missing: tuple[str, ...]     # "NC runs", "FISC questionnaire", "withdrawn (…)"
    at_step: str
    runs: dict                   # "condition/trajectory" -> the counted run's RMSE or None

    @property
    def complete(self) -> bool:
        return not self.missing

    def exclusion(self) -> Exclusion:
        return Exclusion(self.code, self.missing, self.at_step)


@dataclasses.dataclass(frozen=True)
class CollectedStudy:
    """A study's data as the analysis, the report and the planning read it."""
    study: LoadedStudy
    subjects: dict               # code -> CollectedSubject, in enrolment order

    def in_enrolment_order(self) -> list[CollectedSubject]:
        return sorted(self.subjects.values(), key=lambda s: s.idx)

    def rmse_complete(self) -> dict:
        """code -> {condition: RMSE} of the subjects with every condition's RMSE."""
        return {c: s.rmse for c, s in self.subjects.items() if s.rmse_complete}

    def answers_complete(self) -> dict:
        """code -> {condition: {item: answer}} of the subjects with every questionnaire."""
        return {c: s.answers for c, s in self.subjects.items() if s.questionnaire_complete}


def collect(*, store: st.Store, study_id: int) -> CollectedStudy:
    """Per subject: RMSE per condition (mean of the latest complete run of each trajectory)
    and the answers per condition; which subjects are complete and why others are not."""
    import pandas as pd
    study = load_study(store=store, study_id=study_id)
    cfg = study.config
    subjects = st.list_subjects(store=store, study_id=study_id)
    # one rule for the analysis, the export and the report: the runs table's "counted"
    runs = runs_frame(store=store, study_id=study_id)
    latest = runs[runs["counted"]]
    per_run = {code: {f"{r.condition}/{r.trajectory}": None if pd.isna(r.rmse) else float(r.rmse)
                      for r in g.itertuples()}
               for code, g in latest.groupby("subject")}
    # a condition's RMSE needs every trajectory of the study (count skips a missing RMSE)
    per_condition = (latest[latest["trajectory"].isin(cfg.trajectories)]
                     .groupby(["subject", "condition"])["rmse"].agg(["count", "mean"]))
    complete = per_condition.loc[per_condition["count"] == len(cfg.trajectories), "mean"]
    rmse_of = {key: float(v) for key, v in complete.items()}
    answers_of = {}
    for q in st.list_questionnaires(store=store, study_id=study_id):
        answers_of.setdefault(q.subject_id, {})[q.condition] = q.answers
    by_subject = {}
    for s in subjects:
        sp = steps(s)
        rmse, missing = {}, []
        for c in cfg.conditions:
            if (s.code, c) in rmse_of:
                rmse[c] = rmse_of[(s.code, c)]
            else:
                missing.append(f"{c} runs")
        answers = answers_of.get(s.id, {})
        missing_q = [c for c in cfg.conditions if c not in answers]
        if s.withdrawn:   # a drop-out: their data enter no test
            missing = [f"withdrawn ({s.withdrawn_reason})"]
            missing_q = []
        by_subject[s.code] = CollectedSubject(
            code=s.code, idx=s.idx, sequence_index=s.sequence_index, order=tuple(s.order),
            labels=s.labels, trajectories=s.trajectories, rmse=rmse, answers=answers,
            withdrawn=s.withdrawn, rmse_complete=not missing,
            questionnaire_complete=not missing_q and not s.withdrawn,
            missing=tuple(missing + [f"{c} questionnaire" for c in missing_q]),
            at_step=sp[s.step].kind, runs=per_run.get(s.code, {}))
    return CollectedStudy(study=study, subjects=by_subject)


def _pair(values: dict, a: str, b: str):
    codes = sorted(values)
    return (np.array([values[c][a] for c in codes]), np.array([values[c][b] for c in codes]))


@dataclasses.dataclass(frozen=True)
class OutcomeResult:
    """One outcome (RMSE or a questionnaire item): its descriptives and its H1 and H2 tests
    (None when it is in no family of that hypothesis, or with fewer than 3 subjects)."""

    outcome: str
    text: str
    unit: str
    n: int
    descriptives: dict
    H1: stt.PairedTest | None = None
    H2: stt.TOST | None = None

    def to_dict(self) -> dict:
        return {"outcome": self.outcome, "text": self.text, "unit": self.unit, "n": self.n,
                "descriptives": self.descriptives,
                "H1": None if self.H1 is None else self.H1.to_dict(),
                "H2": None if self.H2 is None else self.H2.to_dict()}


@dataclasses.dataclass(frozen=True)
class FamilyResult:
    """A test family as declared, with its tests after the family's correction."""

    family: TestFamily
    tests: tuple

    def to_dict(self) -> dict:
        f = self.family
        return {"name": f.name, "hypothesis": f.hypothesis, "outcomes": list(f.outcomes),
                "alpha": f.alpha, "correction": f.correction,
                "m": f.m if f.m is not None else len(f.outcomes),
                "tests": [{"outcome": t.outcome, "p": _finite(t.p),
                           "p_adjusted": _finite(t.p_adjusted), "alpha": t.alpha,
                           "decision": t.decision} for t in self.tests]}


@dataclasses.dataclass(frozen=True)
class Analysis:
    """Everything ``lisc analyze`` reports; :meth:`to_dict` is its JSON."""

    study: dict
    n: int
    n_enrolled: int
    excluded: tuple
    counterbalancing: dict
    config: StudyConfig
    rmse: OutcomeResult
    questionnaire: dict
    families: tuple
    data_quality: DataQuality
    tests_note: str | None
    #: the collected data the tests were run on (the report reads these, not the store again)
    data: CollectedStudy | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def H1(self) -> stt.PairedTest | None:
        return self.rmse.H1

    @property
    def H2(self) -> stt.TOST | None:
        return self.rmse.H2

    @property
    def descriptives(self) -> dict:
        return self.rmse.descriptives

    def to_dict(self) -> dict:
        cfg = self.config
        return _finite({
            "study": self.study, "n": self.n, "n_enrolled": self.n_enrolled,
            "excluded": [e.to_dict() for e in self.excluded], "counterbalancing": self.counterbalancing,
            "alpha_h1": cfg.alpha_h1, "bonferroni": cfg.bonferroni,
            "alpha_h1_corrected": cfg.alpha_h1_corrected, "alpha_h2": cfg.alpha_h2,
            "tost_bounds": {"rmse": list(cfg.tost_rmse), "items": list(cfg.tost_items)},
            "bounds_justification": cfg.bounds_justification,
            "descriptives": self.rmse.descriptives, "data_quality": self.data_quality.to_dict(),
            "H1": None if self.H1 is None else self.H1.to_dict(),
            "H2": None if self.H2 is None else self.H2.to_dict(),
            "tests_note": self.tests_note,
            "questionnaire": {k: v.to_dict() for k, v in self.questionnaire.items()},
            "families": [f.to_dict() for f in self.families]})


def _raw_tests(values: dict, *, better: str, bounds, outcome: str, unit: str) -> tuple:
    """The H1 and H2 test of one outcome at a provisional α (the families set the real
    one): ``(PairedTest, TOST)``."""
    lisc, nc = _pair(values, "LISC", "NC")
    fisc, lisc2 = _pair(values, "FISC", "LISC")
    h1 = stt.paired_one_tailed(lisc, nc, alternative=better, alpha=0.05, outcome=outcome,
                               unit=unit)
    h2 = stt.tost_paired(fisc, lisc2, bounds[0], bounds[1], alpha=0.05, outcome=outcome,
                         unit=unit)
    return h1, h2, (lisc, nc, fisc, lisc2)


def _apply_families(families, raw: dict) -> tuple:
    """Each family's tests at their corrected levels: ``(family results, {(hyp, outcome):
    test})``. A test's ``alpha`` is the level its raw p is compared with (α/m for
    Bonferroni, α/(m − rank) for Holm, α without correction), and its intervals are at
    that level; the decision is the adjusted p against the family's α (the same)."""
    done, results = {}, []
    for fam in families:
        present = [o for o in fam.outcomes if (fam.hypothesis, o) in raw]
        m = fam.m if fam.m is not None else len(fam.outcomes)
        ps = [raw[(fam.hypothesis, o)][0].p for o in present]
        adj = stt.adjust(ps, method=fam.correction, m=m) if present else []
        rank = {o: r for r, o in enumerate(sorted(present, key=lambda o: ps[present.index(o)]))}
        tests = []
        for o, pa in zip(present, adj):
            if fam.correction == "none":
                level = fam.alpha
            elif fam.correction == "bonferroni":
                level = fam.alpha / m
            else:
                level = fam.alpha / (m - rank[o])
            test, data, bounds, better = raw[(fam.hypothesis, o)]
            if fam.hypothesis == "H1":
                lisc, nc = data
                t = stt.paired_one_tailed(lisc, nc, alternative=better, alpha=level,
                                          outcome=o, unit=test.unit)
            else:
                fisc, lisc2 = data
                t = stt.tost_paired(fisc, lisc2, bounds[0], bounds[1], alpha=level,
                                    outcome=o, unit=test.unit)
            t = dataclasses.replace(t, family=fam.name, family_alpha=fam.alpha,
                                    correction=fam.correction, p_adjusted=pa)
            tests.append(t)
            done[(fam.hypothesis, o)] = t
        results.append(FamilyResult(fam, tuple(tests)))
    return tuple(results), done


def analyze(*, store: st.Store, study_id: int | None = None) -> Analysis:
    """All tables and decisions (``Analysis.to_dict()`` is ``lisc analyze --json``)."""
    studies = st.list_studies(store=store)
    if not studies:
        raise AnalysisError("the database holds no study")
    if study_id is None:
        study_id = studies[-1].id
    data = collect(store=store, study_id=study_id)
    study, subs = data.study, data.subjects
    cfg = study.config
    rmse_ok = data.rmse_complete()
    q_ok = data.answers_complete()
    excluded = tuple(s.exclusion() for s in subs.values() if s.missing)
    n = len(rmse_ok)
    desc = {c: stt.descriptives([v[c] for v in rmse_ok.values()]) for c in cfg.conditions}
    raw = {}   # (hypothesis, outcome) -> (provisional test, data, bounds, alternative)
    outcomes = {"rmse": (rmse_ok, "less", cfg.tost_rmse, "m")}
    q_values = {}
    for it in cfg.items:
        vals = {c: {k: a[k][it.id] for k in cfg.conditions} for c, a in q_ok.items()}
        q_values[it.id] = vals
        outcomes[it.id] = (vals, "greater", cfg.tost_items, "points")
    for o, (vals, better, bounds, unit) in outcomes.items():
        if len(vals) >= 3:
            h1, h2, (lisc, nc, fisc, lisc2) = _raw_tests(vals, better=better, bounds=bounds,
                                                         outcome=o, unit=unit)
            raw[("H1", o)] = (h1, (lisc, nc), bounds, better)
            raw[("H2", o)] = (h2, (fisc, lisc2), bounds, better)
    fam_results, tests = _apply_families(families_of(cfg), raw)
    rmse = OutcomeResult("rmse", "RMSE of the manipulator's tip (d_m)", "m", n, desc,
                         tests.get(("H1", "rmse")), tests.get(("H2", "rmse")))
    q = {}
    for it in cfg.items:
        vals = q_values[it.id]
        q[it.id] = OutcomeResult(
            it.id, it.text, "points", len(vals),
            {k: stt.descriptives([v[k] for v in vals.values()]) for k in cfg.conditions},
            tests.get(("H1", it.id)), tests.get(("H2", it.id)))
    return Analysis(
        study={"id": study_id, "name": cfg.name, "seed": cfg.seed,
               "controllers": study.controllers.source, "v": study.params.v},
        n=n, n_enrolled=len(subs), excluded=excluded,
        counterbalancing=_counterbalancing(cfg, [subs[c] for c in rmse_ok]),
        config=cfg, rmse=rmse, questionnaire=q, families=fam_results,
        data_quality=data_quality(store=store, study_id=study_id,
                                  max_stale_fraction=cfg.max_stale_fraction),
        tests_note=None if n >= 3 else _not_yet(n, len(subs), excluded), data=data)


def _not_yet(n: int, enrolled: int, excluded) -> str:
    """What a study that cannot be tested yet lacks, in words (a study on its first day is
    analysed, reported and exported like any other: issue 22 §11)."""
    if n == 0:
        who = ", ".join(e.subject for e in excluded[:20]) + (" …" if len(excluded) > 20
                                                                 else "")
        return (f"no complete subject yet ({enrolled} enrolled"
                + (f"; incomplete: {who}" if excluded else "") + "): nothing to test")
    return f"n = {n} complete subject(s): the tests need at least 3; descriptives only"


def _counterbalancing(cfg, analysed) -> dict:
    """Positions, carry-over and course orders of the analysed subjects, counted."""
    from study.protocol.allocation import balance
    b = balance([list(s.order) for s in analysed], cfg.conditions,
                [s.trajectories for s in analysed])
    if not analysed:
        note = "no subject analysed yet"
    elif b["balanced"]:
        note = (f"balanced: in the {b['n']} analysed subjects every condition is equally often "
                "in each period, every ordered pair equally often as carry-over, and each "
                "course order equally often within each condition")
    else:
        parts = [k for k, ok in (("positions", b["positions_balanced"]),
                                 ("carry-over", b["carryover_balanced"]),
                                 ("course orders", b.get("courses_balanced", True))) if not ok]
        note = (f"not balanced in the {b['n']} analysed subjects ({', '.join(parts)}; counts "
                "in the report): only whole blocks of 6 sequences balance")
    return {"sequences": 6, **b, "note": note}


@dataclasses.dataclass(frozen=True)
class NotCounted:
    """A trial attempt that does not count (interrupted, restarted, aborted, invalid)."""
    subject: str
    condition: str | None
    trajectory: str
    attempt: int
    status: str
    reason: str | None
    samples: int | None
    stale_samples: int | None


@dataclasses.dataclass(frozen=True)
class DataQuality:
    """Trial attempts by status (only 'complete' ones enter the analysis), the attempts that
    do not count with their reasons, and the stale, paused (s), missed and dropped figures
    of all attempts."""
    attempts: int
    by_status: dict
    not_counted: tuple[NotCounted, ...]
    stale_samples: int
    samples: int
    paused_s: float
    missed_ticks: int
    dropped_inputs: int
    max_stale_fraction: float

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["not_counted"] = [dataclasses.asdict(n) for n in self.not_counted]
        return d


def data_quality(*, store: st.Store, study_id: int, max_stale_fraction: float) -> DataQuality:
    """The study's :class:`DataQuality` (trial runs only)."""
    runs = [r for r in st.list_runs(store=store, study_id=study_id) if r.kind == "trial"]
    by = {}
    for r in runs:
        by[r.status] = by.get(r.status, 0) + 1

    def total(key):
        return sum(getattr(r, key) or 0 for r in runs)
    return DataQuality(
        attempts=len(runs), by_status=by,
        not_counted=tuple(NotCounted(r.subject_code, r.condition, r.trajectory, r.attempt,
                                     r.status, r.reason, r.n_samples, r.stale_samples)
                          for r in runs if r.status not in ("complete", "running")),
        stale_samples=total("stale_samples"), samples=total("n_samples"),
        paused_s=round(total("paused_s"), 3), missed_ticks=total("missed_ticks"),
        dropped_inputs=total("dropped_inputs"), max_stale_fraction=max_stale_fraction)


def _finite(o):
    """NaN/inf → None so the JSON is standard."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
