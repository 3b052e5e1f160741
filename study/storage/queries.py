"""The study's records, written once for every backend: studies, subjects, runs,
questionnaires, the audit log and the samples' reads.

Every function takes keyword-only arguments and a store (template: ``def create_user(*,
session, user_create)``). A store gives ``store.tx()``, one write transaction that excludes
every other writer of the database (SQLite's ``BEGIN IMMEDIATE``; PostgreSQL's transaction
advisory lock), and ``store.read()``; both yield a connection whose ``execute(sql, params)``
takes ``?`` placeholders and whose rows are read by name or by position. The SQL here is
the common part of SQLite's and PostgreSQL's (``RETURNING``, ``ON CONFLICT DO NOTHING``).

Nothing is ever overwritten: a repeated run is a new row, an interrupted or restarted run
keeps its row and its samples.
"""
from __future__ import annotations

import json
import secrets
import time

from study.storage.errors import LinkClosed, NotFound, StoreError
from study.storage.migrations import SAMPLE_COLUMNS
from study.storage.base import Store
from study.storage.rows import RUN_QUALITY, EventRow, QuestionnaireRow, RunRow, StudyRow, SubjectRow

__all__ = ["append_event", "insert_study", "get_study", "list_studies", "add_subject",
           "get_subject", "get_subject_by_token", "list_subjects", "withdraw_subject",
           "set_subject_step", "set_final_notes", "create_run", "finish_run", "complete_run",
           "get_run", "running_run", "list_runs", "join_subject", "set_join_key",
           "study_by_join_key", "id_key", "LinkClosed", "subject_of_participant", "abandon_subject", "interrupt_running_runs", "save_questionnaire",
           "list_questionnaires", "log_event", "list_events", "get_samples", "samples_frame",
           "lateness_p99"]

_SAMPLE_COLS_SQL = ", ".join(f'"{c}"' for c in SAMPLE_COLUMNS)


def append_event(c, kind: str, *, study_id=None, subject_id=None, run_id=None, detail=None,
           at=None) -> None:
    """Append an audit event inside the caller's transaction; the study comes from the
    subject when not given."""
    if study_id is None and subject_id is not None:
        row = c.execute("SELECT study_id FROM subjects WHERE id = ?", (subject_id,)).fetchone()
        study_id = row[0] if row else None
    c.execute("INSERT INTO events (study_id, subject_id, run_id, kind, detail_json, at) "
              "VALUES (?,?,?,?,?,?)", (study_id, subject_id, run_id, kind,
                                       json.dumps(detail or {}), time.time() if at is None else at))


# -- studies ---------------------------------------------------------------------------

def insert_study(*, store: Store, name: str, seed: int, config: dict, config_toml: str | None,
                 controllers: dict, params: dict, only_if_none: bool = False) -> int | None:
    """A new study's id; with ``only_if_none``, None if the database holds a study already
    (decided inside the writers' transaction: servers starting at once create one)."""
    with store.tx() as c:
        if only_if_none and c.execute("SELECT id FROM studies LIMIT 1").fetchone():
            return None
        row = c.execute("INSERT INTO studies (name, seed, config_json, config_toml, "
                        "controllers_json, params_json, created_at) VALUES (?,?,?,?,?,?,?) RETURNING id",
                        (name, seed, json.dumps(config), config_toml, json.dumps(controllers),
                         json.dumps(params), time.time())).fetchone()
        sid = row[0]
        append_event(c, "study_created", study_id=sid, detail={"name": name})
    return sid


def get_study(*, store: Store, study_id: int) -> StudyRow:
    with store.read() as c:
        r = c.execute("SELECT * FROM studies WHERE id = ?", (study_id,)).fetchone()
    if r is None:
        raise NotFound(f"no study {study_id}")
    return StudyRow.from_sql(r)


def list_studies(*, store: Store) -> list[StudyRow]:
    with store.read() as c:
        return [StudyRow.from_sql(r) for r in c.execute("SELECT * FROM studies ORDER BY id")]


# -- subjects --------------------------------------------------------------------------

def add_subject(*, store: Store, study_id: int, code: str, plan_for, age: int | None = None,
                gender: str | None = None) -> SubjectRow:
    """Enrol a subject; ``plan_for(idx, taken)`` gives ``(slot, sequence_index, order, labels,
    trajectories)`` for the ``idx``-th enrolment while the active subjects hold the slots
    ``taken`` (the protocol's allocation decides; the store only persists).

    The enrolment index, the slot and the plan are decided inside the same transaction, so
    two concurrent enrolments cannot get the same index or slot.
    """
    with store.tx() as c:
        if c.execute("SELECT 1 FROM studies WHERE id = ?", (study_id,)).fetchone() is None:
            raise NotFound(f"no study {study_id}")
        if c.execute("SELECT 1 FROM subjects WHERE study_id = ? AND code = ?",
                     (study_id, code)).fetchone():
            raise StoreError(f"subject {code!r} already exists in this study")
        return _insert_subject(c, study_id=study_id, code=code, plan_for=plan_for, age=age,
                               gender=gender)


def _insert_subject(c, *, study_id, code, plan_for, age=None, gender=None,
                    participant_id=None, join_params=None, completion_code=None) -> SubjectRow:
    idx = c.execute("SELECT COUNT(*) FROM subjects WHERE study_id = ?",
                    (study_id,)).fetchone()[0]
    if callable(code):   # decided with the index (an online subject's neutral code)
        code = code(idx)
    taken = {r[0] for r in c.execute(
        "SELECT slot FROM subjects WHERE study_id = ? AND withdrawn_at IS NULL",
        (study_id,))}
    slot, seq, order, labels, trajs = plan_for(idx, taken)
    token = secrets.token_urlsafe(24)
    row = c.execute(
        "INSERT INTO subjects (study_id, code, idx, slot, sequence_index, order_json, "
        "labels_json, trajectories_json, token, age, gender, created_at, participant_id, "
        "join_params_json, completion_code) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) RETURNING id",
        (study_id, code, idx, slot, seq, json.dumps(order), json.dumps(labels),
         json.dumps(trajs), token, age, gender, time.time(), participant_id,
         None if join_params is None else json.dumps(join_params),
         completion_code)).fetchone()
    sid = row[0]
    append_event(c, "subject_added", study_id=study_id, subject_id=sid,
                 detail={"code": code, "idx": idx, "slot": slot, "sequence": seq,
                         "order": order, **({"joined": True} if join_params is not None
                                            else {})})
    return SubjectRow.from_sql(c.execute("SELECT * FROM subjects WHERE id = ?", (sid,)).fetchone())


def join_subject(*, store: Store, study_id: int, participant_id: str | None, params: dict,
                 plan_for, completion_code: str, is_complete, quota: int | None
                 ) -> tuple[SubjectRow, bool]:
    """A subject through the study's enrolment link: ``(subject, created)``. The same
    ``participant_id`` gives the same subject back (never a second allocation); a new one
    is enrolled as :func:`add_subject` does, unless ``quota`` subjects are complete
    (``is_complete(subject)``), which raises :class:`LinkClosed`. One transaction."""
    with store.tx() as c:
        if participant_id is not None:
            r = c.execute("SELECT * FROM subjects WHERE study_id = ? AND participant_id = ?",
                          (study_id, participant_id)).fetchone()
            if r is not None:
                return SubjectRow.from_sql(r), False
        if quota is not None:
            done = sum(1 for r in c.execute("SELECT * FROM subjects WHERE study_id = ?",
                                            (study_id,)).fetchall()
                       if is_complete(SubjectRow.from_sql(r)))
            if done >= quota:
                raise LinkClosed(f"the study is full ({done} of {quota} complete)")

        def code(idx):
            base = f"web-{idx + 1:04d}"
            clash = c.execute("SELECT 1 FROM subjects WHERE study_id = ? AND code = ?",
                              (study_id, base)).fetchone()
            return base if clash is None else f"{base}-{secrets.token_hex(3)}"
        return _insert_subject(c, study_id=study_id, code=code, plan_for=plan_for,
                               participant_id=participant_id, join_params=params,
                               completion_code=completion_code), True


def subject_of_participant(*, store: Store, study_id: int,
                           participant_id: str) -> SubjectRow | None:
    """The study's subject with that platform id, or None."""
    with store.read() as c:
        r = c.execute("SELECT * FROM subjects WHERE study_id = ? AND participant_id = ?",
                      (study_id, participant_id)).fetchone()
    return None if r is None else SubjectRow.from_sql(r)


def set_join_key(*, store: Store, study_id: int, key: str | None) -> None:
    """Give the study's enrolment link a new key (None: no link); the key of the exported
    ids' hash is made once, with the first link, and never changes."""
    with store.tx() as c:
        cur = c.execute("UPDATE studies SET join_key = ?, id_key = COALESCE(id_key, ?) "
                        "WHERE id = ?", (key, secrets.token_hex(32), study_id))
        if cur.rowcount != 1:
            raise NotFound(f"no study {study_id}")
        append_event(c, "join_link_set", study_id=study_id, detail={"open": key is not None})


def study_by_join_key(*, store: Store, key: str) -> StudyRow | None:
    with store.read() as c:
        r = c.execute("SELECT * FROM studies WHERE join_key = ?", (key,)).fetchone()
    return None if r is None else StudyRow.from_sql(r)


def id_key(*, store: Store, study_id: int) -> str | None:
    """The key of the study's participant-id hash (None before its first enrolment link)."""
    with store.read() as c:
        r = c.execute("SELECT id_key FROM studies WHERE id = ?", (study_id,)).fetchone()
    return None if r is None else r[0]


def withdraw_subject(*, store: Store, subject_id: int, reason: str) -> SubjectRow:
    """The subject drops out: their data stay but enter no analysis, they start no run, and
    their slot (their sequence) goes to the next subject enrolled."""
    if not isinstance(reason, str) or not reason.strip():
        raise StoreError("withdraw: a reason is required")
    with store.tx() as c:
        r = c.execute("SELECT * FROM subjects WHERE id = ?", (subject_id,)).fetchone()
        if r is None:
            raise NotFound(f"no subject {subject_id}")
        if r["withdrawn_at"] is not None:
            raise StoreError(f"subject {r['code']!r} is already withdrawn")
        c.execute("UPDATE subjects SET withdrawn_at = ?, withdrawn_reason = ? WHERE id = ?",
                  (time.time(), reason.strip(), subject_id))
        append_event(c, "subject_withdrawn", study_id=r["study_id"], subject_id=subject_id,
               detail={"reason": reason.strip(), "slot": r["slot"]})
        return SubjectRow.from_sql(c.execute("SELECT * FROM subjects WHERE id = ?",
                                             (subject_id,)).fetchone())


def abandon_subject(*, store: Store, subject_id: int, idle_s: float, now: float) -> bool:
    """Take the subject for having abandoned the study, if they are still active and have
    not been heard from for ``idle_s`` (checked again inside the transaction): withdrawn,
    with their slot back to the allocation as a withdrawal's; a run left 'running' is
    aborted with its samples kept. True if they were."""
    with store.tx() as c:
        r = c.execute("SELECT * FROM subjects WHERE id = ?", (subject_id,)).fetchone()
        if r is None or r["withdrawn_at"] is not None:
            return False
        seen = r["last_seen_at"] if r["last_seen_at"] is not None else r["created_at"]
        if now - seen < idle_s:
            return False
        reason = f"abandoned: no activity for {idle_s / 60:.0f} min"
        c.execute("UPDATE subjects SET withdrawn_at = ?, withdrawn_reason = ?, "
                  "abandoned_at = ? WHERE id = ?", (now, reason, now, subject_id))
        for (rid,) in c.execute("SELECT id FROM runs WHERE subject_id = ? AND "
                                "status = 'running'", (subject_id,)).fetchall():
            n = c.execute("SELECT COUNT(*) FROM samples WHERE run_id = ?", (rid,)).fetchone()[0]
            _finish_run(c, run_id=rid, status="aborted", n_samples=n, reason=reason)
        append_event(c, "subject_abandoned", study_id=r["study_id"], subject_id=subject_id,
                     detail={"idle_s": round(now - seen, 1), "slot": r["slot"],
                             "step": r["step"]}, at=now)
        return True


def get_subject(*, store: Store, subject_id: int) -> SubjectRow:
    with store.read() as c:
        r = c.execute("SELECT * FROM subjects WHERE id = ?", (subject_id,)).fetchone()
    if r is None:
        raise NotFound(f"no subject {subject_id}")
    return SubjectRow.from_sql(r)


def get_subject_by_token(*, store: Store, token: str) -> SubjectRow | None:
    with store.read() as c:
        r = c.execute("SELECT * FROM subjects WHERE token = ?", (token,)).fetchone()
    return None if r is None else SubjectRow.from_sql(r)


def list_subjects(*, store: Store, study_id: int) -> list[SubjectRow]:
    with store.read() as c:
        return [SubjectRow.from_sql(r) for r in c.execute(
            "SELECT * FROM subjects WHERE study_id = ? ORDER BY idx", (study_id,))]


def set_subject_step(*, store: Store, subject_id: int, expected: int, step: int,
                     event: str, detail: dict | None = None) -> None:
    """Move a subject from step ``expected`` to ``step`` (compare-and-set), with an event."""
    with store.tx() as c:
        cur = c.execute("UPDATE subjects SET step = ? WHERE id = ? AND step = ?",
                        (step, subject_id, expected))
        if cur.rowcount != 1:
            raise StoreError(f"subject {subject_id} is not at step {expected}")
        append_event(c, event, subject_id=subject_id,
               detail={"from": expected, "to": step, **(detail or {})})


def set_final_notes(*, store: Store, subject_id: int, notes: str) -> None:
    with store.tx() as c:
        c.execute("UPDATE subjects SET final_notes = ? WHERE id = ? AND final_notes IS NULL",
                  (notes, subject_id))


# -- runs ------------------------------------------------------------------------------

def create_run(*, store: Store, subject_id: int, step: int, kind: str, condition: str | None,
               trajectory: str) -> RunRow:
    """A new attempt of the run at ``step``; a still-running attempt is marked interrupted."""
    with store.tx() as c:
        now = time.time()
        for r in c.execute("SELECT id FROM runs WHERE subject_id = ? AND step = ? AND "
                           "status = 'running'", (subject_id, step)).fetchall():
            c.execute("UPDATE runs SET status = 'interrupted', ended_at = ? WHERE id = ?",
                      (now, r[0]))
        attempt = c.execute("SELECT COALESCE(MAX(attempt), 0) + 1 FROM runs WHERE subject_id = ?"
                            " AND step = ?", (subject_id, step)).fetchone()[0]
        row = c.execute("INSERT INTO runs (subject_id, step, kind, condition, trajectory, attempt,"
                        " status, started_at) VALUES (?,?,?,?,?,?, 'running', ?) RETURNING id",
                        (subject_id, step, kind, condition, trajectory, attempt, now)).fetchone()
        rid = row[0]
        append_event(c, "run_started", subject_id=subject_id, run_id=rid,
               detail={"step": step, "attempt": attempt}, at=now)
        return RunRow.from_sql(c.execute("SELECT * FROM runs WHERE id = ?", (rid,)).fetchone())


def finish_run(*, store: Store, run_id: int, status: str, rmse: float | None = None,
               n_samples: int | None = None, reason: str | None = None,
               quality: dict | None = None) -> None:
    """End a running run. ``quality`` holds the run's :data:`RUN_QUALITY` figures."""
    with store.tx() as c:
        _finish_run(c, run_id=run_id, status=status, rmse=rmse, n_samples=n_samples,
                    reason=reason, quality=quality)


def _finish_run(c, *, run_id: int, status: str, rmse=None, n_samples=None, reason=None,
                quality=None) -> dict:
    r = c.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
    if r is None:
        raise NotFound(f"no run {run_id}")
    if r["status"] != "running" and not (status == "restarted" and r["status"] == "complete"):
        raise StoreError(f"run {run_id} is {r['status']}, not running")
    q = {k: (quality or {}).get(k) for k in RUN_QUALITY}
    c.execute("UPDATE runs SET status = ?, ended_at = ?, rmse = COALESCE(?, rmse), "
              "n_samples = COALESCE(?, n_samples), reason = COALESCE(?, reason), "
              "stale_samples = COALESCE(?, stale_samples), paused_s = COALESCE(?, paused_s), "
              "missed_ticks = COALESCE(?, missed_ticks), "
              "dropped_inputs = COALESCE(?, dropped_inputs) WHERE id = ?",
              (status, time.time(), rmse, n_samples, reason, *q.values(), run_id))
    append_event(c, f"run_{status}", subject_id=r["subject_id"], run_id=run_id,
           detail={"reason": reason, "rmse": rmse,
                   **{k: v for k, v in q.items() if v is not None}})
    return dict(r)


def complete_run(*, store: Store, run_id: int, subject_id: int, step: int,
                 rmse: float | None, n_samples: int, quality: dict | None = None) -> None:
    """Record a run complete and move its subject from ``step`` to the next one, in one
    transaction: a crash can never leave a complete run whose subject repeats it."""
    with store.tx() as c:
        r = _finish_run(c, run_id=run_id, status="complete", rmse=rmse, n_samples=n_samples,
                        quality=quality)
        if r["subject_id"] != subject_id or r["step"] != step:
            raise StoreError(f"run {run_id} is not subject {subject_id}'s step {step}")
        cur = c.execute("UPDATE subjects SET step = ? WHERE id = ? AND step = ?",
                        (step + 1, subject_id, step))
        if cur.rowcount != 1:
            raise StoreError(f"subject {subject_id} is not at step {step}")
        append_event(c, "run_done", subject_id=subject_id,
               detail={"from": step, "to": step + 1, "run_id": run_id})


def get_run(*, store: Store, run_id: int) -> RunRow:
    with store.read() as c:
        r = c.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
    if r is None:
        raise NotFound(f"no run {run_id}")
    return RunRow.from_sql(r)


def running_run(*, store: Store, subject_id: int, step: int) -> RunRow | None:
    """The subject's run at ``step`` still marked 'running' (its server stopped or died
    during it), or None."""
    with store.read() as c:
        r = c.execute("SELECT * FROM runs WHERE subject_id = ? AND step = ? AND "
                      "status = 'running' ORDER BY id DESC LIMIT 1",
                      (subject_id, step)).fetchone()
    return None if r is None else RunRow.from_sql(r)


def list_runs(*, store: Store, study_id: int | None = None,
              subject_id: int | None = None) -> list[RunRow]:
    q = ("SELECT runs.*, subjects.code AS subject_code, subjects.idx AS subject_idx "
         "FROM runs JOIN subjects ON subjects.id = runs.subject_id")
    if subject_id is not None:
        q += " WHERE runs.subject_id = ?"
        arg = (subject_id,)
    elif study_id is not None:
        q += " WHERE subjects.study_id = ?"
        arg = (study_id,)
    else:
        arg = ()
    with store.read() as c:
        return [RunRow.from_sql(r) for r in c.execute(q + " ORDER BY runs.id", arg)]


def interrupt_running_runs(*, store: Store) -> list:
    """Startup recovery: every run still 'running' was cut off by a crash. Returns their ids."""
    with store.tx() as c:
        ids = [r[0] for r in c.execute("SELECT id FROM runs WHERE status = 'running'")]
        now = time.time()
        for rid in ids:
            n, stale = c.execute("SELECT COUNT(*), COALESCE(SUM(stale), 0) FROM samples "
                                 "WHERE run_id = ?", (rid,)).fetchone()
            c.execute("UPDATE runs SET status = 'interrupted', ended_at = ?, n_samples = ?, "
                      "stale_samples = ?, reason = 'server stopped during the run' "
                      "WHERE id = ?", (now, n, int(stale), rid))
            sub = c.execute("SELECT subject_id FROM runs WHERE id = ?", (rid,)).fetchone()[0]
            append_event(c, "run_interrupted", subject_id=sub, run_id=rid,
                   detail={"samples_kept": n}, at=now)
    return ids


# -- questionnaires and events ---------------------------------------------------------

def save_questionnaire(*, store: Store, subject_id: int, condition: str, answers: dict,
                       notes: str) -> tuple:
    """Insert once per (subject, condition); a repeat returns the stored row, created=False."""
    with store.tx() as c:
        cur = c.execute("INSERT INTO questionnaires (subject_id, condition, "
                        "answers_json, notes, submitted_at) VALUES (?,?,?,?,?) "
                        "ON CONFLICT DO NOTHING",
                        (subject_id, condition, json.dumps(answers), notes, time.time()))
        created = cur.rowcount == 1
        row = QuestionnaireRow.from_sql(c.execute(
            "SELECT * FROM questionnaires WHERE subject_id = ? AND condition = ?",
            (subject_id, condition)).fetchone())
    return row, created


def list_questionnaires(*, store: Store, study_id: int) -> list[QuestionnaireRow]:
    with store.read() as c:
        return [QuestionnaireRow.from_sql(r) for r in c.execute(
            "SELECT q.*, s.code AS subject_code, s.idx AS subject_idx FROM questionnaires q "
            "JOIN subjects s ON s.id = q.subject_id WHERE s.study_id = ? ORDER BY q.id",
            (study_id,))]


def log_event(*, store: Store, kind: str, study_id: int | None = None,
              subject_id: int | None = None, run_id: int | None = None,
              detail: dict | None = None) -> None:
    with store.tx() as c:
        append_event(c, kind, study_id=study_id, subject_id=subject_id, run_id=run_id, detail=detail)


def list_events(*, store: Store, subject_id: int | None = None,
                run_id: int | None = None, study_id: int | None = None,
                kind: str | None = None) -> list[EventRow]:
    """The audit log, oldest first: a subject's, a run's or (``study_id``) the events logged
    for a study itself; ``kind`` one kind only."""
    q, arg = "SELECT * FROM events", ()
    if subject_id is not None:
        q, arg = q + " WHERE subject_id = ?", (subject_id,)
    elif run_id is not None:
        q, arg = q + " WHERE run_id = ?", (run_id,)
    elif study_id is not None:
        q, arg = q + " WHERE study_id = ?", (study_id,)
    if kind is not None:
        q, arg = q + (" AND" if arg else " WHERE") + " kind = ?", (*arg, kind)
    with store.read() as c:
        return [EventRow.from_sql(r) for r in c.execute(q + " ORDER BY id", arg)]




# -- samples ---------------------------------------------------------------------------

def get_samples(*, store: Store, run_id: int):
    """The run's samples as an (n, len(SAMPLE_COLUMNS)) float array, ordered by k (a NULL,
    which is how SQLite stores a NaN, reads as NaN)."""
    import numpy as np
    with store.read() as c:
        rows = c.execute(f"SELECT {_SAMPLE_COLS_SQL} FROM samples WHERE run_id = ? ORDER BY k",
                         (run_id,)).fetchall()
    return np.array([tuple(r) for r in rows], dtype=float).reshape(-1, len(SAMPLE_COLUMNS))


def samples_frame(*, store: Store, run_id: int):
    """The run's samples as a table (columns :data:`SAMPLE_COLUMNS`, ``k`` an integer),
    ordered by k: what the export writes."""
    import pandas as pd
    df = pd.DataFrame(get_samples(store=store, run_id=run_id), columns=list(SAMPLE_COLUMNS))
    df["k"] = df["k"].astype(int)
    return df


def lateness_p99(*, store: Store, run_ids) -> dict:
    """Each run's 99th percentile of tick lateness (s), by the database's own sort: run id
    → seconds (runs without samples are left out)."""
    out = {}
    with store.read() as c:
        for rid in run_ids:
            n = c.execute("SELECT COUNT(*) FROM samples WHERE run_id = ?", (rid,)).fetchone()[0]
            if not n:
                continue
            off = max(0, int(n * 0.01) - 1)
            row = c.execute("SELECT lateness FROM samples WHERE run_id = ? "
                            "ORDER BY lateness DESC NULLS LAST LIMIT 1 OFFSET ?", (rid, off)).fetchone()
            out[rid] = row[0] if row else None
    return out
