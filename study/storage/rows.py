"""The rows the store returns: frozen, typed, their JSON columns decoded once (in
:mod:`study.storage.sqlite`), so no caller parses stored text."""
from __future__ import annotations

import dataclasses
import json
import sqlite3

__all__ = ["StudyRow", "SubjectRow", "RunRow", "QuestionnaireRow", "EventRow"]


def _json(text, default):
    return default if text is None else json.loads(text)


@dataclasses.dataclass(frozen=True)
class StudyRow:
    """A study: its config, controller set and plant parameters as stored at creation."""
    id: int
    name: str
    seed: int
    config: dict
    config_toml: str | None
    controllers: dict
    params: dict
    created_at: float
    join_key: str | None = dataclasses.field(default=None, repr=False)  # the public link's

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> StudyRow:
        return cls(id=r["id"], name=r["name"], seed=r["seed"], config=_json(r["config_json"], {}),
                   config_toml=r["config_toml"], controllers=_json(r["controllers_json"], {}),
                   params=_json(r["params_json"], {}), created_at=r["created_at"],
                   join_key=r["join_key"])


@dataclasses.dataclass(frozen=True)
class SubjectRow:
    """An enrolled subject: their allocation (order of conditions, blinded labels, courses
    per condition), their protocol step and, once withdrawn, when and why."""
    id: int
    study_id: int
    code: str
    idx: int
    slot: int | None
    sequence_index: int
    order: list
    labels: dict
    trajectories: dict
    token: str = dataclasses.field(repr=False)
    age: int | None
    gender: str | None
    step: int
    final_notes: str | None
    created_at: float
    withdrawn_at: float | None
    withdrawn_reason: str | None
    #: an online study's: the recruitment platform's id (personal data: the export hashes
    #: it), the other query parameters kept, the completion code
    participant_id: str | None = dataclasses.field(default=None, repr=False)
    join_params: dict = dataclasses.field(default_factory=dict, repr=False)
    completion_code: str | None = None
    #: their page's last request or socket (not part of the row's identity: it moves with
    #: every visit)
    last_seen_at: float | None = dataclasses.field(default=None, compare=False)
    abandoned_at: float | None = None       # withdrawn for inactivity (issue 24 §3)

    @property
    def withdrawn(self) -> bool:
        return self.withdrawn_at is not None

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> SubjectRow:
        return cls(id=r["id"], study_id=r["study_id"], code=r["code"], idx=r["idx"],
                   slot=r["slot"], sequence_index=r["sequence_index"],
                   order=_json(r["order_json"], []), labels=_json(r["labels_json"], {}),
                   trajectories=_json(r["trajectories_json"], {}), token=r["token"],
                   age=r["age"], gender=r["gender"], step=r["step"],
                   final_notes=r["final_notes"], created_at=r["created_at"],
                   withdrawn_at=r["withdrawn_at"], withdrawn_reason=r["withdrawn_reason"],
                   participant_id=r["participant_id"],
                   join_params=_json(r["join_params_json"], {}),
                   completion_code=r["completion_code"], last_seen_at=r["last_seen_at"],
                   abandoned_at=r["abandoned_at"])


#: What each finished run records about its own quality (schema v2).
RUN_QUALITY = ("stale_samples", "paused_s", "missed_ticks", "dropped_inputs")


@dataclasses.dataclass(frozen=True)
class RunRow:
    """One attempt of a run; ``subject_code``/``subject_idx`` are filled by listings that
    join the subject."""
    id: int
    subject_id: int
    step: int
    kind: str
    condition: str | None
    trajectory: str
    attempt: int
    status: str
    reason: str | None
    started_at: float
    ended_at: float | None
    n_samples: int | None
    rmse: float | None
    stale_samples: int | None
    paused_s: float | None
    missed_ticks: int | None
    dropped_inputs: int | None
    subject_code: str | None = None
    subject_idx: int | None = None

    def quality(self) -> dict:
        """The run's :data:`RUN_QUALITY` figures (None where not recorded)."""
        return {k: getattr(self, k) for k in RUN_QUALITY}

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> RunRow:
        keys = r.keys()
        return cls(**{f.name: r[f.name] for f in dataclasses.fields(cls) if f.name in keys})


@dataclasses.dataclass(frozen=True)
class QuestionnaireRow:
    """A subject's answers for one condition (item id → answer)."""
    id: int
    subject_id: int
    condition: str
    answers: dict
    notes: str
    submitted_at: float
    subject_code: str | None = None
    subject_idx: int | None = None

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> QuestionnaireRow:
        keys = r.keys()
        return cls(id=r["id"], subject_id=r["subject_id"], condition=r["condition"],
                   answers=_json(r["answers_json"], {}), notes=r["notes"],
                   submitted_at=r["submitted_at"],
                   subject_code=r["subject_code"] if "subject_code" in keys else None,
                   subject_idx=r["subject_idx"] if "subject_idx" in keys else None)


@dataclasses.dataclass(frozen=True)
class EventRow:
    """One audit-log entry."""
    id: int
    study_id: int | None
    subject_id: int | None
    run_id: int | None
    kind: str
    detail: dict
    at: float

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> EventRow:
        return cls(id=r["id"], study_id=r["study_id"], subject_id=r["subject_id"],
                   run_id=r["run_id"], kind=r["kind"], detail=_json(r["detail_json"], {}) or {},
                   at=r["at"])
