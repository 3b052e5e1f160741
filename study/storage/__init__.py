"""The study's storage, behind one interface: ``from study import storage as st``.

========================  ==============================================================
:mod:`.sqlite`            the default store (SQLite through the stdlib, WAL): studies,
                          subjects, runs, questionnaires, the audit log, samples
:mod:`.migrations`        the schema and its forward migrations (``PRAGMA user_version``)
:mod:`.rows`              the frozen, typed rows every read returns
:mod:`.writer`            the sample writer: the live runs' rows in batches, off the loop
:mod:`.lock`              the OS lock that gives one server its database file
:mod:`.errors`            what every backend raises (the app maps each once)
========================  ==============================================================

Callers use only the names below, with keyword arguments and a ``store``; a second backend
(the PostgreSQL store of the capacity issue) provides the same functions.
"""
from study.storage.errors import DatabaseInUse, NotFound, StoreError
from study.storage.lock import DatabaseLock, file_identity, lock_database
from study.storage.migrations import MIGRATIONS, SAMPLE_COLUMNS, SCHEMA_VERSION, migrate
from study.storage.rows import (RUN_QUALITY, EventRow, QuestionnaireRow, RunRow, StudyRow,
                                SubjectRow)
from study.storage.sqlite import (DEFAULT_DB, Store, add_subject, append_event, complete_run,
                                  connect, create_run, finish_run, get_run, get_samples,
                                  get_study, get_subject, get_subject_by_token, insert_samples,
                                  insert_study, interrupt_running_runs, lisc_database_problem,
                                  list_events, list_questionnaires, list_runs, list_studies,
                                  list_subjects, log_event, open_store, samples_frame,
                                  save_questionnaire, set_final_notes, set_subject_step,
                                  withdraw_subject)

__all__ = ["DatabaseInUse", "NotFound", "StoreError", "DatabaseLock", "file_identity",
           "lock_database", "MIGRATIONS", "SAMPLE_COLUMNS", "SCHEMA_VERSION", "migrate",
           "RUN_QUALITY", "EventRow", "QuestionnaireRow", "RunRow", "StudyRow", "SubjectRow",
           "DEFAULT_DB", "Store", "add_subject", "append_event", "complete_run", "connect",
           "create_run", "finish_run", "get_run", "get_samples", "get_study", "get_subject",
           "get_subject_by_token", "insert_samples", "insert_study", "interrupt_running_runs",
           "lisc_database_problem", "list_events", "list_questionnaires", "list_runs",
           "list_studies", "list_subjects", "log_event", "open_store", "samples_frame",
           "save_questionnaire", "set_final_notes", "set_subject_step", "withdraw_subject"]
