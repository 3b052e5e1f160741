"""The default store: SQLite through the stdlib, WAL mode, schema versioned with
``PRAGMA user_version`` and forward migrations (:mod:`.migrations`). The records' functions
are in :mod:`.queries`, written once for this store and the PostgreSQL one."""
from __future__ import annotations

import contextlib
import functools
import itertools
import sqlite3
import threading
from pathlib import Path

from study.storage.base import CommitSteps
from study.storage.errors import StoreError
from study.storage.migrations import SAMPLE_COLUMNS, migrate

__all__ = ["SqliteStore", "DEFAULT_DB", "connect", "lisc_database_problem", "open_sqlite",
           "insert_samples", "SQLITE_COMMIT"]

DEFAULT_DB = "data/lisc.db"


class SqliteStore:
    """One connection shared behind a lock (``check_same_thread=False``), WAL mode.

    The sample writer opens its own connection to the same file (SQLite allows one writer
    at a time; WAL lets readers proceed meanwhile, and ``busy_timeout`` waits for the lock).
    """

    kind = "sqlite"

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

    @property
    def db(self) -> str:
        return self.path

    @property
    def where(self) -> str:
        return self.path

    def tx(self):
        """``with store.tx() as c:`` — one locked transaction."""
        return _Tx(self)

    @contextlib.contextmanager
    def read(self):
        """``with store.read() as c:`` — the connection, behind the lock."""
        with self.lock:
            yield self.conn

    @contextlib.contextmanager
    def snapshot(self):
        """A read transaction: every statement in it sees the same moment of the database."""
        with self.lock:
            self.conn.execute("BEGIN")
            try:
                yield self.conn
            finally:
                self.conn.execute("COMMIT")

    def checkpoint(self) -> None:
        """Fold the write-ahead log into the file when nothing else holds it (best effort)."""
        try:
            with self.lock:
                self.conn.execute("PRAGMA wal_checkpoint(PASSIVE)")
        except sqlite3.Error:
            pass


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



def open_sqlite(path: str = DEFAULT_DB) -> SqliteStore:
    try:
        return SqliteStore(path)
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"cannot open database {path}: {exc}") from None


# -- samples ---------------------------------------------------------------------------

_INSERT_SAMPLES = (f'INSERT OR IGNORE INTO samples (run_id, {", ".join(chr(34) + c + chr(34) for c in SAMPLE_COLUMNS)}) '
                   f'VALUES ({", ".join("?" * (len(SAMPLE_COLUMNS) + 1))})')


def insert_samples(conn: sqlite3.Connection, run_id: int, rows) -> None:
    """Insert sample rows (each in :data:`SAMPLE_COLUMNS` order) inside the caller's transaction."""
    # tolist() once: iterating a numpy row makes a scalar object per element (5x slower).
    listed = rows.tolist() if hasattr(rows, "tolist") else [list(map(float, r)) for r in rows]
    conn.executemany(_INSERT_SAMPLES, [(run_id, int(r[0]), *r[1:]) for r in listed])


def _insert_batches(conn: sqlite3.Connection, batches) -> None:
    """Insert ``batches`` (``(run_id, rows)`` pairs: the writer's
    :class:`~study.storage.writer.RowBuffer`, in run order) inside the caller's
    transaction, as statements of :data:`_CHUNK` rows each."""
    # One executemany for the whole commit: a live commit holds one one-row batch per run
    # and tick (3,750 at 300 sessions), and a call per batch cost more than its row. Eight
    # rows a statement: 8.3 against 9.7 µs of CPU a row in one-row statements.
    # Generators, not lists: each statement's parameters are made just before sqlite binds
    # them and freed after (a list of a commit's rows was one long hold of the GIL, and
    # enough new objects to set off the GC in this thread).
    rows = ((run_id, int(r[0]), *r[1:]) for run_id, b in batches for r in b.tolist())
    rest = []

    def statements():
        while True:
            chunk = list(itertools.islice(rows, _CHUNK))
            if len(chunk) < _CHUNK:
                rest.extend(chunk)
                return
            yield list(itertools.chain.from_iterable(chunk))
    conn.executemany(_insert_rows_sql(_CHUNK), statements())
    if rest:
        conn.execute(_insert_rows_sql(len(rest)), list(itertools.chain.from_iterable(rest)))


#: Rows per INSERT statement of the sample writer (19 parameters a row).
_CHUNK = 8


@functools.lru_cache(maxsize=_CHUNK + 1)
def _insert_rows_sql(n: int) -> str:
    """``INSERT OR IGNORE INTO samples … VALUES (…), …`` with ``n`` rows of parameters."""
    one = f'({", ".join("?" * (len(SAMPLE_COLUMNS) + 1))})'
    return _INSERT_SAMPLES.rsplit(" VALUES ", 1)[0] + " VALUES " + ", ".join([one] * n)


#: The sample writer's commit on an SQLite connection.
SQLITE_COMMIT = CommitSteps("BEGIN IMMEDIATE", (sqlite3.Error,), _insert_batches)
