"""The protocol as a persisted state machine per subject (SPEC §5).

consent → instructions → familiarisation → for each condition: its two runs, then the
questionnaire → final notes → done.

The subject's position is ``subjects.step``, an index into :func:`steps`; every transition is
a compare-and-set with an audit event. A crash leaves the current run 'running'; recovery
marks it 'interrupted' and the subject, still at that step, repeats the run as a new attempt.
The experimenter can restart a run (the reason is recorded); nothing is overwritten.
"""
from __future__ import annotations

import dataclasses
import math

from study import storage as st
from study.storage.rows import QuestionnaireRow, RunRow
from study.protocol.config import StudyConfig
from study.protocol.runs import RunStatus, StepKind, controller_of, label_of, run_kind

__all__ = ["Step", "steps", "n_runs", "plan_for_subject", "course", "Protocol", "ProtocolError"]


class ProtocolError(ValueError):
    """A request out of order, or invalid answers (the message says which)."""


@dataclasses.dataclass(frozen=True)
class Step:
    kind: StepKind
    condition: str | None = None
    trajectory: str | None = None
    index: int = 0                # the run's number among the trial runs (1..6), 0 otherwise

    @property
    def drives(self) -> bool:
        """True if this step drives a run (the familiarisation or a trial run)."""
        return self.kind.drives

    @property
    def controller(self) -> str:
        """The controller this step's run drives (NC for the familiarisation)."""
        return controller_of(self.condition)

    def label(self, labels: dict) -> str | None:
        """The neutral label the subject sees for this step's run (``labels``: theirs)."""
        return label_of(self.condition, labels)


def plan_for_subject(config: StudyConfig, idx: int, slot: int | None = None):
    """``(sequence_index, order, labels, trajectories)`` of the subject enrolled idx-th in
    ``slot`` (default: idx), by :func:`study.protocol.allocation.allocate` (permuted blocks)."""
    from study.protocol.allocation import allocate
    return allocate(config, idx if slot is None else slot, idx)


def course(kind: str, trajectory: str | None, config: StudyConfig, v: float):
    """The track a run drives: a trial run's course of its type, or the familiarisation's own
    course (another seed: practice must not rehearse the trial step course)."""
    from controllers.references import FAMILIARISATION_SEED, TrackConfig, make_track
    if kind in (StepKind.FAMILIARISATION, "familiarisation"):
        return make_track(TrackConfig(kind="step", duration=config.familiarisation_s, v=v,
                                      seed=FAMILIARISATION_SEED))
    return make_track(TrackConfig(kind=trajectory, duration=config.run_s, v=v))


def steps(subject: st.SubjectRow) -> list[Step]:
    """The subject's protocol, one :class:`Step` each: consent, instructions, the
    familiarisation, then per condition of their order its runs and its questionnaire, the
    final questions, done. ``subject.step`` indexes this list."""
    order = subject.order
    trajs = subject.trajectories
    out = [Step(StepKind.CONSENT), Step(StepKind.INSTRUCTIONS),
           Step(StepKind.FAMILIARISATION, trajectory="step")]
    n = 0
    for c in order:
        for t in trajs[c]:
            n += 1
            out.append(Step(StepKind.RUN, c, t, n))
        out.append(Step(StepKind.QUESTIONNAIRE, c))
    out += [Step(StepKind.FINAL), Step(StepKind.DONE)]
    return out


def n_runs(subject: st.SubjectRow) -> int:
    """How many trial runs the subject drives (a run step's ``index`` counts up to it)."""
    return sum(len(subject.trajectories[c]) for c in subject.order)


class Protocol:
    """Protocol operations on a study's subjects; the store is the only state."""

    def __init__(self, store: st.Store, config: StudyConfig):
        self.store = store
        self.config = config

    # -- reading ----------------------------------------------------------------------
    def subject(self, subject_id: int) -> st.SubjectRow:
        return st.get_subject(store=self.store, subject_id=subject_id)

    def current(self, subject_id: int) -> Step:
        s = self.subject(subject_id)
        return steps(s)[s.step]

    # -- transitions ------------------------------------------------------------------
    @staticmethod
    def _active(subject: dict) -> None:
        if subject.withdrawn:
            raise ProtocolError("this subject has withdrawn from the study")

    def _advance(self, subject: dict, expect_kind: str, event: str, detail=None) -> Step:
        self._active(subject)
        sp = steps(subject)
        cur = sp[subject.step]
        if cur.kind != expect_kind:
            raise ProtocolError(f"expected step '{cur.kind}', not '{expect_kind}'")
        st.set_subject_step(store=self.store, subject_id=subject.id, expected=subject.step,
                            step=subject.step + 1, event=event, detail=detail)
        return sp[subject.step + 1]

    def consent(self, subject_id: int) -> Step:
        return self._advance(self.subject(subject_id), "consent", "consented")

    def instructions_done(self, subject_id: int) -> Step:
        return self._advance(self.subject(subject_id), "instructions", "instructions_read")

    def start_run(self, subject_id: int) -> tuple[RunRow, Step]:
        """Open a new attempt of the current run (or familiarisation); ``(run, step)``."""
        s = self.subject(subject_id)
        self._active(s)
        cur = steps(s)[s.step]
        if not cur.drives:
            raise ProtocolError(f"no run to start: the subject is at '{cur.kind}'")
        run = st.create_run(store=self.store, subject_id=subject_id, step=s.step,
                            kind=str(run_kind(cur.kind)),
                            condition=cur.condition, trajectory=cur.trajectory or "step")
        return run, cur

    def complete_run(self, run_id: int, *, rmse: float | None, n_samples: int,
                     quality: dict | None = None) -> Step:
        """The run is complete: record it and advance the subject, in one transaction
        (``rmse`` in m; None or NaN is stored as NULL)."""
        run = st.get_run(store=self.store, run_id=run_id)
        s = self.subject(run.subject_id)
        if run.step != s.step:
            raise ProtocolError("this run is not the subject's current step")
        st.complete_run(store=self.store, run_id=run_id, subject_id=s.id, step=s.step,
                        rmse=None if rmse is None or not math.isfinite(rmse)
                        else float(rmse),
                        n_samples=n_samples, quality=quality)
        return steps(s)[s.step + 1]

    def restart_run(self, subject_id: int, *, reason: str, ended=None) -> Step:
        """Repeat the current run, or the one just completed (if nothing came after it).

        The current run if it has an attempt (a running one is marked 'restarted', with the
        sample count and quality figures of ``ended``, the
        :class:`~study.protocol.runs.RunOutcome` of the live run that was stopped); else the run just
        completed, if the step right before is a run: it keeps its data, is marked
        'restarted' and the subject goes back to it. Either way a new attempt follows.
        """
        if not reason or not reason.strip():
            raise ProtocolError("restart: a reason is required")
        s = self.subject(subject_id)
        sp = steps(s)
        cur = sp[s.step]
        runs = st.list_runs(store=self.store, subject_id=subject_id)
        started_here = any(r.step == s.step for r in runs)
        prev_is_run = s.step > 0 and sp[s.step - 1].drives
        if cur.drives and (started_here or not prev_is_run):
            for r in runs:
                if r.step == s.step and r.status == RunStatus.RUNNING:
                    mine = ended is not None and ended.run_id == r.id
                    st.finish_run(store=self.store, run_id=r.id, status=RunStatus.RESTARTED,
                                  reason=reason, n_samples=ended.n_samples if mine else None,
                                  quality=ended.quality.as_dict() if mine else None)
            st.log_event(store=self.store, kind="run_restart", study_id=s.study_id,
                         subject_id=subject_id, detail={"step": s.step, "reason": reason})
            return cur
        prev = s.step - 1
        if prev >= 0 and sp[prev].drives:
            done = [r for r in runs if r.step == prev and r.status == RunStatus.COMPLETE]
            for r in done:
                st.finish_run(store=self.store, run_id=r.id, status=RunStatus.RESTARTED,
                              reason=reason)
            st.set_subject_step(store=self.store, subject_id=subject_id, expected=s.step,
                                step=prev, event="run_restart",
                                detail={"reason": reason, "step": prev})
            return sp[prev]
        raise ProtocolError(f"no run to restart: the subject is at '{cur.kind}'")

    def validate_answers(self, answers: dict) -> dict:
        items = {i.id: i for i in self.config.items}
        if not isinstance(answers, dict):
            raise ProtocolError("answers: expected an object")
        missing = [k for k in items if k not in answers]
        extra = [k for k in answers if k not in items]
        if missing or extra:
            raise ProtocolError(f"answers: missing {missing}, unknown {extra}")
        out = {}
        for k, it in items.items():
            v = answers[k]
            if isinstance(v, bool) or not isinstance(v, int) or not (it.min <= v <= it.max):
                raise ProtocolError(f"answers.{k}: expected an integer {it.min}..{it.max}, got {v!r}")
            out[k] = v
        return out

    def submit_questionnaire(self, subject_id: int, answers: dict,
                             notes: str = "") -> tuple[QuestionnaireRow, bool]:
        """Store the answers for the current condition; ``(row, created)``.

        A repeat of the same submission (a double click, a resent request) after the step
        moved on returns the stored row with ``created=False`` and changes nothing.
        """
        answers = self.validate_answers(answers)
        if not isinstance(notes, str) or len(notes) > 5000:
            raise ProtocolError("notes: expected text of at most 5000 characters")
        s = self.subject(subject_id)
        self._active(s)
        sp = steps(s)
        cur = sp[s.step]
        if cur.kind != StepKind.QUESTIONNAIRE:
            prev = sp[s.step - 1] if s.step > 0 else None
            if prev is not None and prev.kind == StepKind.QUESTIONNAIRE:
                rows = [q for q in st.list_questionnaires(store=self.store, study_id=s.study_id)
                        if q.subject_id == subject_id and q.condition == prev.condition]
                if rows:
                    return rows[0], False
            raise ProtocolError(f"no questionnaire due: the subject is at '{cur.kind}'")
        row, created = st.save_questionnaire(store=self.store, subject_id=subject_id,
                                             condition=cur.condition, answers=answers,
                                             notes=notes)
        self._advance(s, "questionnaire", "questionnaire_submitted",
                      {"condition": cur.condition})
        return row, created

    def submit_final(self, subject_id: int, notes: str = "") -> Step:
        if not isinstance(notes, str) or len(notes) > 5000:
            raise ProtocolError("notes: expected text of at most 5000 characters")
        s = self.subject(subject_id)
        self._active(s)
        st.set_final_notes(store=self.store, subject_id=subject_id, notes=notes)
        return self._advance(s, "final", "finished")
