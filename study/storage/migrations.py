"""The SQLite schema, versioned with ``PRAGMA user_version``: one forward migration per
version, each in its own transaction, with a foreign-key check before it commits."""
from __future__ import annotations

import sqlite3

from study.storage.errors import StoreError

__all__ = ["SCHEMA_VERSION", "SAMPLE_COLUMNS", "TABLES", "MIGRATIONS", "migrate"]

SCHEMA_VERSION = 5

#: The samples table's columns in v1, written out: a stored schema is history and is not
#: derived from the code of the day. (The closed loop's record, ``controllers.loop.COLUMNS``,
#: must equal :data:`SAMPLE_COLUMNS`; a test says so, so a new column needs a migration.)
_V1_SAMPLE_COLUMNS = ("k", "t", "s", "d_m", "d_alpha", "d_v", "d_theta", "r_m", "kappa",
                      "u_a", "uh_a", "uh_alpha", "axis_0", "axis_1", "stale", "paused",
                      "lateness")
#: Columns a later schema version added to the samples table, with that version.
_ADDED_SAMPLE_COLUMNS = {"view": 3}
#: The samples table's columns at :data:`SCHEMA_VERSION`, in the order rows are written.
SAMPLE_COLUMNS = _V1_SAMPLE_COLUMNS + tuple(_ADDED_SAMPLE_COLUMNS)
#: Every table at :data:`SCHEMA_VERSION`: its columns in their stored order and the key its
#: rows are ordered by (both backends; a test reads the fresh databases' own lists).
TABLES = {
    "studies": (("id", "name", "seed", "config_json", "config_toml", "controllers_json",
                 "params_json", "created_at", "join_key", "id_key"), ("id",)),
    "subjects": (("id", "study_id", "code", "idx", "sequence_index", "order_json",
                  "labels_json", "trajectories_json", "token", "age", "gender", "step",
                  "final_notes", "created_at", "slot", "withdrawn_at", "withdrawn_reason",
                  "participant_id", "join_params_json", "completion_code", "last_seen_at",
                  "abandoned_at"),
                 ("id",)),
    "runs": (("id", "subject_id", "step", "kind", "condition", "trajectory", "attempt",
              "status", "reason", "started_at", "ended_at", "n_samples", "rmse",
              "stale_samples", "paused_s", "missed_ticks", "dropped_inputs"), ("id",)),
    "questionnaires": (("id", "subject_id", "condition", "answers_json", "notes",
                        "submitted_at"), ("id",)),
    "events": (("id", "study_id", "subject_id", "run_id", "kind", "detail_json", "at"),
               ("id",)),
    "samples": (("run_id",) + SAMPLE_COLUMNS, ("run_id", "k")),
}
_SAMPLE_COLS_SQL = ", ".join(f'"{c}" REAL' for c in _V1_SAMPLE_COLUMNS if c != "k")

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
    # v5: online studies. A study's public enrolment link (its key, rotatable) and the key
    # of the participant ids' hash in the export; a subject's recruitment-platform id (one
    # subject per id and study), the other query parameters they came with, their
    # completion code, when their page was last heard from and when they were taken for
    # having abandoned the study.
    5: """
    ALTER TABLE studies ADD COLUMN join_key TEXT;
    ALTER TABLE studies ADD COLUMN id_key TEXT;
    CREATE UNIQUE INDEX studies_join_key ON studies (join_key);
    ALTER TABLE subjects ADD COLUMN participant_id TEXT;
    ALTER TABLE subjects ADD COLUMN join_params_json TEXT;
    ALTER TABLE subjects ADD COLUMN completion_code TEXT;
    ALTER TABLE subjects ADD COLUMN last_seen_at REAL;
    ALTER TABLE subjects ADD COLUMN abandoned_at REAL;
    CREATE UNIQUE INDEX subjects_participant ON subjects (study_id, participant_id)
    """,
}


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
