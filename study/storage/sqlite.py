"""The study database: SQLite through the stdlib, WAL mode, schema versioned with
``PRAGMA user_version`` and forward migrations.

Every function takes keyword-only arguments and the :class:`Store` (template: ``def
create_user(*, session, user_create)``), so another backend can replace this module without
touching callers. Nothing is ever overwritten: a repeated run is a new row, an interrupted or
restarted run keeps its row and its samples.
"""
from __future__ import annotations

import json
import secrets
import sqlite3
import threading
import time
from pathlib import Path

from study.storage.errors import DatabaseInUse, NotFound, StoreError
from study.storage.lock import DatabaseLock, file_identity, lock_database
from study.storage.migrations import MIGRATIONS, SAMPLE_COLUMNS, SCHEMA_VERSION, migrate
from study.storage.rows import RUN_QUALITY, EventRow, QuestionnaireRow, RunRow, StudyRow, SubjectRow

__all__ = ["Store", "open_store", "StoreError", "NotFound", "SCHEMA_VERSION", "SAMPLE_COLUMNS",
           "insert_study", "get_study", "list_studies", "add_subject", "get_subject",
           "get_subject_by_token", "list_subjects", "withdraw_subject", "set_subject_step", "create_run",
           "finish_run", "get_run", "list_runs", "interrupt_running_runs", "save_questionnaire",
           "list_questionnaires", "log_event", "append_event", "list_events", "insert_samples", "get_samples",
           "samples_frame",
           "set_final_notes", "DEFAULT_DB", "complete_run", "RUN_QUALITY", "DatabaseInUse", "lock_database", "lisc_database_problem",
           "file_identity", "DatabaseLock", "MIGRATIONS", "migrate", "connect", "StudyRow", "SubjectRow", "RunRow", "QuestionnaireRow", "EventRow"]

DEFAULT_DB = "data/lisc.db"


class Store:
    """One connection shared behind a lock (``check_same_thread=False``), WAL mode.

    The sample writer opens its own connection to the same file (SQLite allows one writer
    at a time; WAL lets readers proceed meanwhile, and ``busy_timeout`` waits for the lock).
    """

    def __init__(self, path: str):
        self.path = str(path)
        self.lock = threading.RLock()
        self.conn = connect(self.path)
        migrate(self.conn)

    def close(self, timeout: float = -1) -> bool:
        """Close the connection; with a ``timeout`` (s), give up if another thread still holds
        the store (e.g. waiting on a locked database) and return False."""
        if not self.lock.acquire(timeout=timeout):
            return False
        try:
            self.conn.close()
        finally:
            self.lock.release()
        return True

    def reopen(self, path: str) -> None:
        """Point the store at another file (the rescue copy after the database file was
        removed or replaced under the server): later reads and writes go there."""
        with self.lock:
            try:
                self.conn.close()
            except sqlite3.Error:
                pass
            self.path = str(path)
            self.conn = connect(self.path)
            migrate(self.conn)

    def tx(self):
        """``with store.tx() as c:`` — one locked transaction."""
        return _Tx(self)


class _Tx:
    def __init__(self, store):
        self.store = store

    def __enter__(self):
        self.store.lock.acquire()
        try:
            self.store.conn.execute("BEGIN IMMEDIATE")
        except BaseException:
            # A BEGIN that fails (the file locked by another program past the busy timeout,
            # read-only, gone) must not keep the lock: every later request would hang on it.
            self.store.lock.release()
            raise
        return self.store.conn

    def __exit__(self, et, ev, tb):
        try:
            if et is None:
                self.store.conn.execute("COMMIT")
            else:
                self.store.conn.execute("ROLLBACK")
        finally:
            self.store.lock.release()
        return False


def connect(path: str) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions are explicit), WAL, foreign keys on."""
    if path != ":memory:":
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=10.0)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable at each checkpoint, safe on crash
    conn.execute("PRAGMA foreign_keys=ON")
    conn.execute("PRAGMA busy_timeout=10000")
    return conn


def lisc_database_problem(path: str) -> str | None:
    """Why the file at ``path`` is not an existing lisc database, or None if it is one.
    Read-only: nothing is created or written (``lisc analyze`` on an empty file used to
    write a schema into it)."""
    p = Path(path)
    if not p.is_file():
        return f"no such database: {path}"
    if p.stat().st_size == 0:
        return f"no lisc database: {path} is an empty file"
    try:
        conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True)
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            has = conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' "
                               "AND name = 'studies'").fetchone()
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        return f"no lisc database: {path} ({exc})"
    if not version or has is None:
        return f"no lisc database: {path} is an SQLite file without lisc's tables"
    return None


def open_store(path: str = DEFAULT_DB) -> Store:
    try:
        return Store(path)
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"cannot open database {path}: {exc}") from None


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
                 controllers: dict, params: dict) -> int:
    with store.tx() as c:
        cur = c.execute("INSERT INTO studies (name, seed, config_json, config_toml, "
                        "controllers_json, params_json, created_at) VALUES (?,?,?,?,?,?,?)",
                        (name, seed, json.dumps(config), config_toml, json.dumps(controllers),
                         json.dumps(params), time.time()))
        sid = cur.lastrowid
        append_event(c, "study_created", study_id=sid, detail={"name": name})
    return sid


def get_study(*, store: Store, study_id: int) -> StudyRow:
    with store.lock:
        r = store.conn.execute("SELECT * FROM studies WHERE id = ?", (study_id,)).fetchone()
    if r is None:
        raise NotFound(f"no study {study_id}")
    return StudyRow.from_sql(r)


def list_studies(*, store: Store) -> list[StudyRow]:
    with store.lock:
        return [StudyRow.from_sql(r) for r in store.conn.execute("SELECT * FROM studies ORDER BY id")]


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
        idx = c.execute("SELECT COUNT(*) FROM subjects WHERE study_id = ?",
                        (study_id,)).fetchone()[0]
        taken = {r[0] for r in c.execute(
            "SELECT slot FROM subjects WHERE study_id = ? AND withdrawn_at IS NULL",
            (study_id,))}
        slot, seq, order, labels, trajs = plan_for(idx, taken)
        token = secrets.token_urlsafe(24)
        cur = c.execute(
            "INSERT INTO subjects (study_id, code, idx, slot, sequence_index, order_json, "
            "labels_json, trajectories_json, token, age, gender, created_at) "
            "VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            (study_id, code, idx, slot, seq, json.dumps(order), json.dumps(labels),
             json.dumps(trajs), token, age, gender, time.time()))
        sid = cur.lastrowid
        append_event(c, "subject_added", study_id=study_id, subject_id=sid,
               detail={"code": code, "idx": idx, "slot": slot, "sequence": seq,
                       "order": order})
        return SubjectRow.from_sql(c.execute("SELECT * FROM subjects WHERE id = ?", (sid,)).fetchone())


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


def get_subject(*, store: Store, subject_id: int) -> SubjectRow:
    with store.lock:
        r = store.conn.execute("SELECT * FROM subjects WHERE id = ?", (subject_id,)).fetchone()
    if r is None:
        raise NotFound(f"no subject {subject_id}")
    return SubjectRow.from_sql(r)


def get_subject_by_token(*, store: Store, token: str) -> SubjectRow | None:
    with store.lock:
        r = store.conn.execute("SELECT * FROM subjects WHERE token = ?", (token,)).fetchone()
    return None if r is None else SubjectRow.from_sql(r)


def list_subjects(*, store: Store, study_id: int) -> list[SubjectRow]:
    with store.lock:
        return [SubjectRow.from_sql(r) for r in store.conn.execute(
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
        cur = c.execute("INSERT INTO runs (subject_id, step, kind, condition, trajectory, attempt,"
                        " status, started_at) VALUES (?,?,?,?,?,?, 'running', ?)",
                        (subject_id, step, kind, condition, trajectory, attempt, now))
        rid = cur.lastrowid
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
    with store.lock:
        r = store.conn.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
    if r is None:
        raise NotFound(f"no run {run_id}")
    return RunRow.from_sql(r)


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
    with store.lock:
        return [RunRow.from_sql(r) for r in store.conn.execute(q + " ORDER BY runs.id", arg)]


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
        cur = c.execute("INSERT OR IGNORE INTO questionnaires (subject_id, condition, "
                        "answers_json, notes, submitted_at) VALUES (?,?,?,?,?)",
                        (subject_id, condition, json.dumps(answers), notes, time.time()))
        created = cur.rowcount == 1
        row = QuestionnaireRow.from_sql(c.execute(
            "SELECT * FROM questionnaires WHERE subject_id = ? AND condition = ?",
            (subject_id, condition)).fetchone())
    return row, created


def list_questionnaires(*, store: Store, study_id: int) -> list[QuestionnaireRow]:
    with store.lock:
        return [QuestionnaireRow.from_sql(r) for r in store.conn.execute(
            "SELECT q.*, s.code AS subject_code, s.idx AS subject_idx FROM questionnaires q "
            "JOIN subjects s ON s.id = q.subject_id WHERE s.study_id = ? ORDER BY q.id",
            (study_id,))]


def log_event(*, store: Store, kind: str, study_id: int | None = None,
              subject_id: int | None = None, run_id: int | None = None,
              detail: dict | None = None) -> None:
    with store.tx() as c:
        append_event(c, kind, study_id=study_id, subject_id=subject_id, run_id=run_id, detail=detail)


def list_events(*, store: Store, subject_id: int | None = None,
                run_id: int | None = None) -> list[EventRow]:
    q, arg = "SELECT * FROM events", ()
    if subject_id is not None:
        q, arg = q + " WHERE subject_id = ?", (subject_id,)
    elif run_id is not None:
        q, arg = q + " WHERE run_id = ?", (run_id,)
    with store.lock:
        return [EventRow.from_sql(r) for r in store.conn.execute(q + " ORDER BY id", arg)]


# -- samples ---------------------------------------------------------------------------

_INSERT_SAMPLES = (f'INSERT OR IGNORE INTO samples (run_id, {", ".join(chr(34) + c + chr(34) for c in SAMPLE_COLUMNS)}) '
                   f'VALUES ({", ".join("?" * (len(SAMPLE_COLUMNS) + 1))})')


def insert_samples(conn: sqlite3.Connection, run_id: int, rows) -> None:
    """Insert sample rows (each in :data:`SAMPLE_COLUMNS` order) inside the caller's transaction."""
    # tolist() once: iterating a numpy row makes a scalar object per element (5x slower).
    listed = rows.tolist() if hasattr(rows, "tolist") else [list(map(float, r)) for r in rows]
    conn.executemany(_INSERT_SAMPLES, [(run_id, int(r[0]), *r[1:]) for r in listed])


def get_samples(*, store: Store, run_id: int):
    """The run's samples as an (n, len(SAMPLE_COLUMNS)) float array, ordered by k."""
    import numpy as np
    cols = ", ".join(f'"{c}"' for c in SAMPLE_COLUMNS)
    with store.lock:
        rows = store.conn.execute(f"SELECT {cols} FROM samples WHERE run_id = ? ORDER BY k",
                                  (run_id,)).fetchall()
    return np.array([tuple(r) for r in rows], dtype=float).reshape(-1, len(SAMPLE_COLUMNS))


def samples_frame(*, store: Store, run_id: int):
    """The run's samples as a table (columns :data:`SAMPLE_COLUMNS`, ``k`` an integer),
    ordered by k: what the export writes."""
    import pandas as pd
    cols = ", ".join(f'"{c}"' for c in SAMPLE_COLUMNS)
    with store.lock:
        df = pd.read_sql_query(f"SELECT {cols} FROM samples WHERE run_id = ? ORDER BY k",
                               store.conn, params=(run_id,))
    df["k"] = df["k"].astype(int)
    return df
