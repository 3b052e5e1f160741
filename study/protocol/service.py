"""Study-level operations shared by the CLI, the pilot and the web app."""
from __future__ import annotations

import dataclasses

from controllers import ControllerSet, VMParams

from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.designs import load_controller_set
from study.protocol.allocation import next_slot
from study.protocol.steps import Protocol, plan_for_subject

__all__ = ["create_study", "load_study", "enrol", "join", "abandon_inactive", "LoadedStudy"]


@dataclasses.dataclass(frozen=True)
class LoadedStudy:
    id: int
    config: StudyConfig
    controllers: ControllerSet
    params: VMParams
    protocol: Protocol


def create_study(*, store: st.Store, config: StudyConfig, config_toml: str | None = None,
                 only_if_none: bool = False) -> int | None:
    """Create a study; its controller set is resolved now and frozen into the database.
    With ``only_if_none``, only in a database without one (else None)."""
    cs, params = load_controller_set(config.controllers, v=config.v)
    return st.insert_study(store=store, name=config.name, seed=config.seed,
                           config=config.to_dict(), config_toml=config_toml,
                           controllers=cs.to_dict(), params=params.to_dict(),
                           only_if_none=only_if_none)


def load_study(*, store: st.Store, study_id: int) -> LoadedStudy:
    row = st.get_study(store=store, study_id=study_id)
    config = StudyConfig.from_dict(row.config)
    return LoadedStudy(id=study_id, config=config,
                       controllers=ControllerSet.from_dict(row.controllers),
                       params=VMParams.from_dict(row.params),
                       protocol=Protocol(store, config))


#: What an enrolment accepts (the API's request schema takes its limits from here).
CODE_MAX = 64
AGE_RANGE = (1, 129)
GENDER_MAX = 32


def enrol(*, store: st.Store, study: LoadedStudy, code: str, age: int | None = None,
          gender: str | None = None) -> st.SubjectRow:
    lo, hi = AGE_RANGE
    if not isinstance(code, str) or not code.strip() or len(code) > CODE_MAX:
        raise ValueError(f"code: expected a subject ID of 1..{CODE_MAX} characters")
    if age is not None and (isinstance(age, bool) or not isinstance(age, int)
                            or not lo <= age <= hi):
        raise ValueError(f"age: expected an integer between {lo} and {hi}")
    if gender is not None and (not isinstance(gender, str) or len(gender) > GENDER_MAX):
        raise ValueError(f"gender: expected text of at most {GENDER_MAX} characters")
    return st.add_subject(store=store, study_id=study.id, code=code.strip(),
                          plan_for=lambda idx, taken: _plan(study.config, idx, taken),
                          age=age, gender=gender)


def join(*, store: st.Store, study: LoadedStudy, participant_id: str | None,
         params: dict) -> tuple[st.SubjectRow, bool]:
    """A subject through the study's enrolment link (:mod:`.enrolment`): the one with this
    participant id, or a new one enrolled through the same allocation as :func:`enrol`;
    ``(subject, created)``. :class:`study.storage.LinkClosed` once the quota is full."""
    from study.protocol.enrolment import new_completion_code
    from study.protocol.steps import steps
    return st.join_subject(store=store, study_id=study.id, participant_id=participant_id,
                           params=params,
                           plan_for=lambda idx, taken: _plan(study.config, idx, taken),
                           completion_code=new_completion_code(),
                           is_complete=lambda s: not s.withdrawn and
                           steps(s)[s.step].kind == "done",
                           quota=study.config.enrolment.quota)


def abandon_inactive(*, store: st.Store, study: LoadedStudy, now: float | None = None,
                     active=frozenset()) -> list[int]:
    """Online subjects not heard from for the study's ``abandon_after_min`` (and not in
    ``active``: a socket open or a run live on some server) are abandoned: withdrawn, their
    slot back to the allocation, an audit event (issue 24 §3). Complete subjects and lab
    subjects never are. The ids abandoned now."""
    import time
    from study.protocol.steps import steps
    e = study.config.enrolment
    if not e.open:
        return []
    now = time.time() if now is None else now
    idle = e.abandon_after_min * 60.0
    out = []
    for s in st.list_subjects(store=store, study_id=study.id):
        if s.completion_code is None or s.withdrawn or s.id in active or \
                steps(s)[s.step].kind == "done":
            continue
        if now - (s.last_seen_at or s.created_at) >= idle and \
                st.abandon_subject(store=store, subject_id=s.id, idle_s=idle, now=now):
            out.append(s.id)
    return out


def _plan(config: StudyConfig, idx: int, taken: set) -> tuple:
    """``(slot, sequence_index, order, labels, trajectories)`` of the ``idx``-th enrolment:
    the lowest slot no active subject holds (a withdrawn subject's is reused first)."""
    slot = next_slot(taken)
    return (slot, *plan_for_subject(config, idx, slot))
