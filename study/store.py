"""The study database: SQLite through the stdlib, WAL mode, schema versioned with
``PRAGMA user_version`` and forward migrations.

Every function takes keyword-only arguments and the :class:`Store` (template: ``def
create_user(*, session, user_create)``), so another backend can replace this module without
touching callers. Nothing is ever overwritten: a repeated run is a new row, an interrupted or
restarted run keeps its row and its samples.
"""
from __future__ import annotations

import json
import os
import secrets
import sqlite3
import threading
import time
from pathlib import Path

from controllers.loop import COLUMNS

from .rows import RUN_QUALITY, EventRow, QuestionnaireRow, RunRow, StudyRow, SubjectRow

__all__ = ["Store", "open_store", "StoreError", "NotFound", "SCHEMA_VERSION", "SAMPLE_COLUMNS",
           "insert_study", "get_study", "list_studies", "add_subject", "get_subject",
           "get_subject_by_token", "list_subjects", "withdraw_subject", "set_subject_step", "create_run",
           "finish_run", "get_run", "list_runs", "interrupt_running_runs", "save_questionnaire",
           "list_questionnaires", "log_event", "append_event", "list_events", "insert_samples", "get_samples",
           "samples_frame",
           "set_final_notes", "DEFAULT_DB", "complete_run", "RUN_QUALITY", "DatabaseInUse", "lock_database", "lisc_database_problem",
           "file_identity", "StudyRow", "SubjectRow", "RunRow", "QuestionnaireRow", "EventRow"]

DEFAULT_DB = "data/lisc.db"
SAMPLE_COLUMNS = tuple(c for c in COLUMNS)
SCHEMA_VERSION = 4


class StoreError(RuntimeError):
    """A request the data does not allow (unknown id, a step out of order, …)."""


class NotFound(StoreError):
    """No row with that id (the web app answers 404)."""


#: Columns a later schema version added to the samples table (not in v1's CREATE TABLE).
_ADDED_SAMPLE_COLUMNS = {"view": 3}
_SAMPLE_COLS_SQL = ", ".join(f'"{c}" REAL' for c in SAMPLE_COLUMNS
                             if c != "k" and c not in _ADDED_SAMPLE_COLUMNS)

MIGRATIONS = {
    1: f"""
    CREATE TABLE studies (
        id INTEGER PRIMARY KEY,
        name TEXT NOT NULL,
        seed INTEGER NOT NULL,
        config_json TEXT NOT NULL,
        config_toml TEXT,
        controllers_json TEXT NOT NULL,
        params_json TEXT NOT NULL,
        created_at REAL NOT NULL
    );
    CREATE TABLE subjects (
        id INTEGER PRIMARY KEY,
        study_id INTEGER NOT NULL REFERENCES studies(id),
        code TEXT NOT NULL,
        idx INTEGER NOT NULL,
        sequence_index INTEGER NOT NULL,
        order_json TEXT NOT NULL,
        labels_json TEXT NOT NULL,
        trajectories_json TEXT NOT NULL,
        token TEXT NOT NULL UNIQUE,
        age INTEGER,
        gender TEXT,
        step INTEGER NOT NULL DEFAULT 0,
        final_notes TEXT,
        created_at REAL NOT NULL,
        UNIQUE (study_id, code),
        UNIQUE (study_id, idx)
    );
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        subject_id INTEGER NOT NULL REFERENCES subjects(id),
        step INTEGER NOT NULL,
        kind TEXT NOT NULL CHECK (kind IN ('familiarisation', 'trial')),
        condition TEXT,
        trajectory TEXT NOT NULL,
        attempt INTEGER NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('running', 'complete', 'interrupted',
                                               'restarted', 'aborted')),
        reason TEXT,
        started_at REAL NOT NULL,
        ended_at REAL,
        n_samples INTEGER,
        rmse REAL,
        UNIQUE (subject_id, step, attempt)
    );
    CREATE TABLE samples (
        run_id INTEGER NOT NULL REFERENCES runs(id),
        "k" INTEGER NOT NULL,
        {_SAMPLE_COLS_SQL},
        PRIMARY KEY (run_id, "k")
    ) WITHOUT ROWID;
    CREATE TABLE questionnaires (
        id INTEGER PRIMARY KEY,
        subject_id INTEGER NOT NULL REFERENCES subjects(id),
        condition TEXT NOT NULL,
        answers_json TEXT NOT NULL,
        notes TEXT NOT NULL DEFAULT '',
        submitted_at REAL NOT NULL,
        UNIQUE (subject_id, condition)
    );
    CREATE TABLE events (
        id INTEGER PRIMARY KEY,
        study_id INTEGER,
        subject_id INTEGER,
        run_id INTEGER,
        kind TEXT NOT NULL,
        detail_json TEXT NOT NULL DEFAULT '{{}}',
        at REAL NOT NULL
    );
    CREATE INDEX events_subject ON events(subject_id);
    CREATE INDEX runs_subject ON runs(subject_id);
    """,
    # v2: a run records its data quality, and a run with too much stale input is 'invalid'
    # (repeated like an interrupted one). SQLite cannot change a CHECK in place: the table is
    # rebuilt (the documented create-copy-drop-rename sequence, foreign keys off meanwhile).
    2: """
    CREATE TABLE runs_v2 (
        id INTEGER PRIMARY KEY,
        subject_id INTEGER NOT NULL REFERENCES subjects(id),
        step INTEGER NOT NULL,
        kind TEXT NOT NULL CHECK (kind IN ('familiarisation', 'trial')),
        condition TEXT,
        trajectory TEXT NOT NULL,
        attempt INTEGER NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('running', 'complete', 'interrupted',
                                               'restarted', 'aborted', 'invalid')),
        reason TEXT,
        started_at REAL NOT NULL,
        ended_at REAL,
        n_samples INTEGER,
        rmse REAL,
        stale_samples INTEGER,
        paused_s REAL,
        missed_ticks INTEGER,
        dropped_inputs INTEGER,
        UNIQUE (subject_id, step, attempt)
    );
    INSERT INTO runs_v2 (id, subject_id, step, kind, condition, trajectory, attempt, status,
                         reason, started_at, ended_at, n_samples, rmse)
        SELECT id, subject_id, step, kind, condition, trajectory, attempt, status, reason,
               started_at, ended_at, n_samples, rmse FROM runs;
    DROP TABLE runs;
    ALTER TABLE runs_v2 RENAME TO runs;
    CREATE INDEX runs_subject ON runs(subject_id);
    """,
    # v3: every sample records the view the subject had (0 top-down, 1 chase); samples of
    # runs recorded before v3 have NULL there (unknown, read as NaN).
    3: """
    ALTER TABLE samples ADD COLUMN "view" REAL
    """,
    # v4: allocation by slots in permuted blocks (a withdrawn subject's slot is reused by
    # the next enrolment); subjects enrolled before v4 keep slot = idx.
    4: """
    ALTER TABLE subjects ADD COLUMN slot INTEGER;
    ALTER TABLE subjects ADD COLUMN withdrawn_at REAL;
    ALTER TABLE subjects ADD COLUMN withdrawn_reason TEXT;
    UPDATE subjects SET slot = idx
    """,
}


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
        self.store.conn.execute("BEGIN IMMEDIATE")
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


class DatabaseInUse(StoreError):
    """Another lisc server holds the database."""


class DatabaseLock:
    """Exclusive OS locks on ``<db>.lock`` and on the database file itself, held while this
    object lives (the kernel drops them when the process dies, kill -9 included, so a crash
    never blocks the restart)."""

    def __init__(self, fd: int, path: Path, db_fd: int | None = None):
        self.fd, self.path, self.db_fd = fd, path, db_fd

    def release(self) -> None:
        for name in ("db_fd", "fd"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)


def _flock_holder(fd: int) -> str:
    """The pid holding a flock on the file open at ``fd`` (from ``/proc/locks``), or "?"."""
    s_ = os.fstat(fd)
    want = f"{os.major(s_.st_dev):02x}:{os.minor(s_.st_dev):02x}:{s_.st_ino}"
    try:
        with open("/proc/locks") as f:
            for line in f:
                parts = line.split()
                if len(parts) > 5 and parts[1] == "FLOCK" and parts[5] == want:
                    return parts[4]
    except OSError:
        pass
    return "?"


def lock_database(path: str) -> DatabaseLock:
    """Take the database for this process, or raise :class:`DatabaseInUse` naming the pid
    of the process that has it.

    The lock follows the file, not the name it was given (issue 22 §7): the lock file sits
    beside the database's resolved path (a symlink leads to the same one), and the database
    file itself is locked too, so a hard link (another name for the same inode, with its
    own WAL: a second server there would corrupt the study) is refused as well. flock is
    independent of the POSIX locks SQLite takes on the same file; this fd stays open until
    the server ends, so its close cannot drop SQLite's locks under it.
    """
    import fcntl
    db = Path(path).resolve()
    db.parent.mkdir(parents=True, exist_ok=True)
    lock = db.with_name(db.name + ".lock")
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise DatabaseInUse(f"database {path} is in use by another lisc server "
                            f"(pid {pid})") from None
    try:
        db_fd = os.open(db, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        os.close(fd)
        raise
    try:
        fcntl.flock(db_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _flock_holder(db_fd)
        os.close(db_fd)
        os.close(fd)
        raise DatabaseInUse(f"database {path} is in use by another lisc server under "
                            f"another name of the same file (pid {pid})") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return DatabaseLock(fd, lock, db_fd)


def file_identity(path: str):
    """``(device, inode)`` of the file at ``path``, or None if there is none."""
    try:
        st_ = os.stat(path)
    except OSError:
        return None
    return (st_.st_dev, st_.st_ino)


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


def migrate(conn: sqlite3.Connection) -> int:
    """Apply the migrations above the file's ``user_version``; return the new version."""
    v = conn.execute("PRAGMA user_version").fetchone()[0]
    if v > SCHEMA_VERSION:
        raise StoreError(f"database schema v{v} is newer than this lisc (v{SCHEMA_VERSION})")
    if v == SCHEMA_VERSION:
        return v
    # A table rebuild must not cascade or fail on the references into it; the pragma only
    # takes effect outside a transaction.
    conn.execute("PRAGMA foreign_keys=OFF")
    try:
        for target in range(v + 1, SCHEMA_VERSION + 1):
            conn.execute("BEGIN IMMEDIATE")
            try:
                for stmt in MIGRATIONS[target].split(";"):
                    if stmt.strip():
                        conn.execute(stmt)
                if conn.execute("PRAGMA foreign_key_check").fetchone() is not None:
                    raise StoreError(f"migration to v{target} broke a foreign key")
                conn.execute(f"PRAGMA user_version = {target}")
                conn.execute("COMMIT")
            except Exception:
                conn.execute("ROLLBACK")
                raise
    finally:
        conn.execute("PRAGMA foreign_keys=ON")
    return SCHEMA_VERSION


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
    """Enrol a subject; ``plan_for(idx, slot)`` gives ``(sequence_index, order, labels,
    trajectories)``.

    The enrolment index, the slot (the lowest one no active subject holds: a withdrawn
    subject's is reused) and the plan are decided inside the same transaction, so two
    concurrent enrolments cannot get the same index or slot.
    """
    from .allocation import next_slot
    with store.tx() as c:
        if c.execute("SELECT 1 FROM studies WHERE id = ?", (study_id,)).fetchone() is None:
            raise NotFound(f"no study {study_id}")
        if c.execute("SELECT 1 FROM subjects WHERE study_id = ? AND code = ?",
                     (study_id, code)).fetchone():
            raise StoreError(f"subject {code!r} already exists in this study")
        idx = c.execute("SELECT COUNT(*) FROM subjects WHERE study_id = ?",
                        (study_id,)).fetchone()[0]
        slot = next_slot(r[0] for r in c.execute(
            "SELECT slot FROM subjects WHERE study_id = ? AND withdrawn_at IS NULL",
            (study_id,)))
        seq, order, labels, trajs = plan_for(idx, slot)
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
