"""The study's storage, behind one interface: ``from study import storage as st``.

========================  ==============================================================
:mod:`.queries`           the records, written once for both stores: studies, subjects,
                          runs, questionnaires, the audit log, the samples' reads
:mod:`.sqlite`            the default store (SQLite through the stdlib, WAL)
:mod:`.postgres`          the shared store (PostgreSQL through psycopg 3 and a pool)
:mod:`.migrations`        the schema and its forward migrations (SQLite's; PostgreSQL's
                          are the same versions in :mod:`.postgres`)
:mod:`.rows`              the frozen, typed rows every read returns
:mod:`.writer`            the sample writer: the live runs' rows in batches, off the loop
:mod:`.copy`              a whole database copied between any two stores, and verified
:mod:`.lock`              the OS lock that gives one server its database file
:mod:`.errors`            what every backend raises (the app maps each once)
========================  ==============================================================

``--db`` is a file path (SQLite) or ``postgresql://user@host:port/db``: :func:`open_store`,
:func:`database_problem` and :func:`lock_for_server` take either.
"""
import sqlite3

import psycopg

from study.storage.base import Store, beside, describe, is_url
from study.storage.errors import DatabaseInUse, LinkClosed, NotFound, StoreError, first_line
from study.storage.lock import DatabaseLock, file_identity, lock_database
from study.storage.migrations import MIGRATIONS, SAMPLE_COLUMNS, SCHEMA_VERSION, migrate
from study.storage.queries import (add_subject, append_event, complete_run, create_run,
                                   finish_run, get_run, get_samples, get_study, get_subject,
                                   get_subject_by_token, insert_study, interrupt_running_runs,
                                   lateness_p99, list_events, list_questionnaires, list_runs,
                                   list_studies, list_subjects, log_event, running_run,
                                   join_subject, set_join_key, study_by_join_key, id_key,
                                   abandon_subject, subject_of_participant,
                                   samples_frame,
                                   save_questionnaire, set_final_notes, set_subject_step,
                                   withdraw_subject)
from study.storage.rows import (RUN_QUALITY, EventRow, QuestionnaireRow, RunRow, StudyRow,
                                SubjectRow)
from study.storage.sqlite import (DEFAULT_DB, SqliteStore, connect, insert_samples,
                                  lisc_database_problem, open_sqlite)

#: The drivers' own errors: a database that cannot be used right now (locked, read-only,
#: full, unreachable). The request can be repeated; nothing of it was half-written.
DRIVER_ERRORS = (sqlite3.Error, psycopg.Error)


def open_store(db: str = DEFAULT_DB) -> Store:
    """The store ``db`` names: a PostgreSQL URL or an SQLite file (created if missing)."""
    if is_url(db):
        from study.storage.postgres import PostgresStore
        return PostgresStore(db)
    return open_sqlite(db)


def database_problem(db: str) -> str | None:
    """Why ``db`` is not an existing lisc database, or None if it is one. Nothing is created
    or written; a URL is never taken for a path."""
    if is_url(db):
        from study.storage.postgres import pg_database_problem
        return pg_database_problem(db)
    return lisc_database_problem(db)


def lock_for_server(db: str, worker: str | None = None):
    """Take ``db`` for one server (an OS lock on the file; a PostgreSQL advisory lock held
    on the server's own connection), or for the worker ``worker`` among others (PostgreSQL
    only), or raise :class:`DatabaseInUse`. ``.release()`` it."""
    if is_url(db):
        from study.storage.postgres import lock_pg_database
        return lock_pg_database(db, worker)
    if worker is not None:
        raise StoreError("workers share a PostgreSQL database; an SQLite file is one "
                         "server's (give --db postgresql://…)")
    return lock_database(db)


__all__ = ["Store", "beside", "describe", "is_url", "DatabaseInUse", "NotFound", "StoreError",
           "DRIVER_ERRORS", "first_line", "LinkClosed", "join_subject", "set_join_key",
           "study_by_join_key", "id_key", "abandon_subject", "subject_of_participant", "DatabaseLock", "file_identity", "lock_database", "MIGRATIONS",
           "SAMPLE_COLUMNS", "SCHEMA_VERSION", "migrate", "RUN_QUALITY", "EventRow",
           "QuestionnaireRow", "RunRow", "StudyRow", "SubjectRow", "DEFAULT_DB", "SqliteStore",
           "connect", "insert_samples", "lisc_database_problem", "open_sqlite", "open_store",
           "database_problem", "lock_for_server", "add_subject", "append_event",
           "complete_run", "create_run", "finish_run", "get_run", "get_samples", "get_study",
           "get_subject", "get_subject_by_token", "insert_study", "interrupt_running_runs",
           "lateness_p99", "list_events", "list_questionnaires", "list_runs", "list_studies",
           "list_subjects", "log_event", "running_run", "samples_frame", "save_questionnaire",
           "set_final_notes", "set_subject_step", "withdraw_subject"]
