"""A run's life, in one place: the names of its steps, statuses and phases, what a run
drives (controller, label, course kind), and the rule and the record of its end.

Everything that ends a run — the live server's manager, the pilot's virtual subjects, a
restart — decides the status with :func:`judge_end` and records it with :func:`end_run`
(one transaction). Nothing else writes a run's end.

The enums are ``StrEnum``: a member equals its stored text (``RunStatus.COMPLETE ==
"complete"``), so rows read back from the database compare with them directly.
"""
from __future__ import annotations

import dataclasses
import enum
import math

__all__ = ["StepKind", "RunKind", "RunStatus", "Phase", "RunQuality", "RunOutcome",
           "judge_end", "end_run", "PRACTICE_LABEL", "PRACTICE_CONTROLLER", "run_kind",
           "controller_of", "label_of", "ENDED_EARLY"]


class StepKind(enum.StrEnum):
    """A step of a subject's protocol (SPEC §5)."""
    CONSENT = "consent"
    INSTRUCTIONS = "instructions"
    FAMILIARISATION = "familiarisation"
    RUN = "run"
    QUESTIONNAIRE = "questionnaire"
    FINAL = "final"
    DONE = "done"

    @property
    def drives(self) -> bool:
        """True for the steps that drive a run (the familiarisation and a trial run)."""
        return self in (StepKind.FAMILIARISATION, StepKind.RUN)


class RunKind(enum.StrEnum):
    """A run row's kind: the familiarisation's practice or a trial run."""
    FAMILIARISATION = "familiarisation"
    TRIAL = "trial"


class RunStatus(enum.StrEnum):
    """A run row's status. Only ``complete`` trial runs are analysed; every other end keeps
    the row and its samples, and the subject drives the run again as a new attempt."""
    RUNNING = "running"
    COMPLETE = "complete"
    INVALID = "invalid"          # all samples, but too many with stale input
    ABORTED = "aborted"          # the experimenter stopped it
    RESTARTED = "restarted"      # the experimenter asked for it again (with a reason)
    INTERRUPTED = "interrupted"  # a crash, a shutdown, an internal error


#: The ends that a run with all its samples overrides (it is recorded complete instead).
ENDED_EARLY = (RunStatus.INTERRUPTED, RunStatus.ABORTED, RunStatus.RESTARTED)


class Phase(enum.StrEnum):
    """Where a live run is (what the subject's page shows)."""
    WAITING = "waiting"
    COUNTDOWN = "countdown"
    RUNNING = "running"
    PAUSED = "paused"
    FINISHED = "finished"        # all samples
    ENDED = "ended"              # stopped before its end


#: The familiarisation is free practice with the plain vehicle controller, shown as this.
PRACTICE_LABEL = "Practice"
PRACTICE_CONTROLLER = "NC"


def run_kind(step_kind: str) -> RunKind:
    """The run row kind a driving step records: ``run`` → ``trial``."""
    if step_kind == StepKind.RUN:
        return RunKind.TRIAL
    if step_kind == StepKind.FAMILIARISATION:
        return RunKind.FAMILIARISATION
    raise ValueError(f"step '{step_kind}' drives no run")


def controller_of(condition: str | None) -> str:
    """The controller a run drives: its condition's, or NC for the familiarisation (which
    has no condition)."""
    return condition or PRACTICE_CONTROLLER


def label_of(condition: str | None, labels: dict) -> str | None:
    """The neutral label the subject sees: their blinded label of the condition, or
    "Practice" for the familiarisation."""
    return PRACTICE_LABEL if not condition else labels.get(condition)


@dataclasses.dataclass(frozen=True)
class RunQuality:
    """A run's data-quality figures, recorded on its row (schema v2)."""
    stale_samples: int = 0       # samples driven on held input older than the timeout
    paused_s: float = 0.0        # seconds paused (socket, viewer, input, database, experimenter)
    missed_ticks: int = 0        # ticks later than one period
    dropped_inputs: int = 0      # out-of-order input messages, never applied

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """How a run ended: what is (or was) recorded on its row."""
    run_id: int
    status: RunStatus
    reason: str | None
    n_samples: int
    rmse: float | None
    quality: RunQuality


def judge_end(run_id: int, asked: str, *, step_kind: str, samples_done: bool, n_samples: int,
              rmse: float | None, quality: RunQuality, max_stale_fraction: float,
              reason: str | None = None) -> RunOutcome:
    """The status a run ends with, given what asked to end it (``asked``).

    A run that has all its samples (``samples_done``) is ``complete`` whatever asked to end
    it (an abort, a crash report or a shutdown racing the last tick). A complete trial run
    with stale input in more than ``max_stale_fraction`` of its ``n_samples`` is ``invalid``
    (SPEC §5: the run is repeated). ``rmse`` (m; None for a run without samples) is kept
    for complete and invalid runs only.
    """
    status = RunStatus(asked)
    if samples_done and status in ENDED_EARLY:
        status, reason = RunStatus.COMPLETE, None
    stale = quality.stale_samples
    if status == RunStatus.COMPLETE and step_kind == StepKind.RUN and n_samples and \
            stale > max_stale_fraction * n_samples:
        status = RunStatus.INVALID
        reason = (f"stale input in {stale} of {n_samples} samples ({stale / n_samples:.1%}, "
                  f"limit {max_stale_fraction:.1%}): the run is repeated")
    keep = status in (RunStatus.COMPLETE, RunStatus.INVALID) and rmse is not None \
        and math.isfinite(rmse)
    return RunOutcome(run_id=run_id, status=status, reason=reason, n_samples=n_samples,
                      rmse=float(rmse) if keep else None, quality=quality)


def end_run(protocol, outcome: RunOutcome):
    """Record ``outcome`` in one transaction; the subject's next step for a complete run
    (it advances in the same transaction), else None.

    A ``restarted`` outcome is recorded by :meth:`Protocol.restart_run` instead, in the
    transaction that also logs the restart and its reason.
    """
    from study import storage as st
    if outcome.status == RunStatus.RESTARTED:
        raise ValueError("a restart is recorded by Protocol.restart_run (with its reason)")
    if outcome.status == RunStatus.COMPLETE:
        return protocol.complete_run(outcome.run_id, rmse=outcome.rmse,
                                     n_samples=outcome.n_samples,
                                     quality=outcome.quality.as_dict())
    st.finish_run(store=protocol.store, run_id=outcome.run_id, status=str(outcome.status),
                  rmse=outcome.rmse, n_samples=outcome.n_samples, reason=outcome.reason,
                  quality=outcome.quality.as_dict())
    return None
