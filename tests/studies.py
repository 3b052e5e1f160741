"""The study set-up the tests share: a study of the given settings with one subject who
has consented and read the instructions (their next step is the familiarisation drive)."""
from __future__ import annotations

from study.protocol.config import StudyConfig
from study.protocol.service import LoadedStudy, create_study, enrol, load_study
from study.storage.rows import SubjectRow

__all__ = ["subject_ready_to_drive"]


def subject_ready_to_drive(store, *, code: str | None = None,
                           **config) -> tuple[LoadedStudy, SubjectRow]:
    """A new study (``StudyConfig(**config)``) in ``store`` and one subject enrolled in it
    (``code``, default ``S<study id>``), past consent and instructions."""
    sid = create_study(store=store, config=StudyConfig(**config))
    study = load_study(store=store, study_id=sid)
    subj = enrol(store=store, study=study, code=code or f"S{sid}")
    study.protocol.consent(subj.id)
    study.protocol.instructions_done(subj.id)
    return study, subj
