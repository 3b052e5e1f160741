"""The sample writer: the 25 Hz loops hand rows over and never wait; one thread owns
its own connection, batches the rows and commits at least every ``flush_interval`` seconds
(default 0.5 s), so a crash loses at most the last second.

If the database cannot be written (read-only, disk full, locked for too long), rows stay in
memory up to ``max_buffer_rows`` and the writer retries each interval; ``status()`` reports
the error, and rows past the bound are counted as dropped, never lost silently: once the
database takes writes again, each run's dropped rows are written to the audit log
(``samples_dropped``, with the count and the error).

The server's writer (:meth:`SampleWriter.for_server`) commits to SQLite through a child
process (:class:`~study.storage.sqlite_process.SqliteProcess`): the insert's work is then
outside the server's interpreter, and the loop no longer waits for the GIL behind it.

Audit events raised on the server's event loop (pauses, sockets, rejected messages) go
through a queue (:meth:`event`), so the loop never waits on a locked database.

The database file removed or replaced under the server (``rm``, ``mv other.db lisc.db``, a
copy over it in place) is noticed at the next commit interval: the path no longer names the
file the writer opened (device + inode), or SQLite finds the file is not the database it was.
The writer then saves everything its open connection still sees (``VACUUM INTO``) and the
rows in its buffer into a new file beside the path, ``<name>.rescued-<UTC time>.db``, tells
the owner of the other connection (``on_moved``, under that connection's ``lock``) and from
then on writes there; the error, which
names that file, stays in ``status()`` until the server is restarted, and ``on_fatal`` is
called once (the server pauses every run and starts no new ones).

Given a PostgreSQL URL instead of a path, the writer keeps its own connection to that
database and sends each commit's rows in one ``COPY``; a server that is down or refuses is
a database that cannot be written (rows buffered, retried each interval, as above). There
is no file to lose; rows the database still refuses at stop go to an SQLite file,
``data/<database name>.db.unsaved-<UTC time>.db``.
"""
from __future__ import annotations

import logging
import queue
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

from study.storage import queries as _q
from study.storage.base import beside, describe, is_url
from study.storage.errors import StoreError
from study.storage.lock import file_identity
from study.storage.migrations import migrate
from study.storage.sqlite import SQLITE_COMMIT, connect as sqlite_connect

log = logging.getLogger("lisc.writer")

__all__ = ["SampleWriter", "RowBuffer"]


class SampleWriter:
    #: The writer's own wait for SQLite's lock (ms). It retries every interval with the rows
    #: buffered, so a long wait only delays the error report and a shutdown.
    BUSY_MS = 250

    def __init__(self, path: str, *, flush_interval: float = 0.5,
                 max_buffer_rows: int = 100 * 25 * 600, connect=None,
                 max_events: int = 100_000, lock=None, on_moved=None, on_fatal=None):
        # Default bound: 10 minutes of 100 sessions at 25 Hz (1.5 M rows, ~200 MB).
        self.path = str(path)
        self._pg = is_url(self.path)
        if connect is None and self._pg:
            from study.storage.postgres import pg_connect as connect
        elif connect is None:
            connect = sqlite_connect
        # The writer owns only its own connection. Whoever owns another connection to the
        # file (the app's Store) hands in its lock, held while the writer moves to a rescue
        # file, and ``on_moved(path)``, called under that lock so it can follow.
        self._others_lock = lock
        self._on_moved = on_moved
        self.on_fatal = on_fatal         # called once, from this thread, with the message
        self.fatal: str | None = None    # the database file was lost: sticky until restart
        self.rescue_path: str | None = None
        self.unsaved_path: str | None = None
        self._identity = None            # (device, inode) of the file first opened
        # rescue and unsaved files are named after the database
        self._origin = Path(path) if not self._pg else beside(self.path, "db")
        self._lost: str | None = None    # why the file is no longer the database (thread)
        self._stop_deadline: float | None = None   # set by close()
        # path or URL -> connection (tests inject faults); its shutdown(), if it has one, is
        # called when the writer stops
        self._connect = connect
        self.max_events = int(max_events)
        self._events: list = []          # audit events not yet committed
        self._touches: dict = {}         # subject -> when their page was last heard
        self.dropped_events = 0
        self._dropped_by_run: dict = {}  # run id -> rows dropped, not yet in the audit log
        self.flush_interval = float(flush_interval)
        self.max_buffer_rows = int(max_buffer_rows)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        # Rows come through a list of their own, not the queue: a live run submits one row
        # per tick (3,750 items a second at 150 sessions), and taking them one by one off a
        # queue was the thread's longest hold of the GIL, which the loop waits for after
        # each of its system calls. The thread takes the whole list at once.
        self._handed = RowBuffer()     # submitted, not yet taken
        self._handed_rows = 0
        self._hand_lock = threading.Lock()
        self._pending = RowBuffer()    # not yet committed
        self._pending_rows = 0
        self.committed_rows = 0
        self.dropped_rows = 0
        self.error: str | None = None
        self.last_commit = time.monotonic()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lisc-sample-writer", daemon=True)
        self._thread.start()

    @classmethod
    def for_server(cls, store, **kw) -> "SampleWriter":
        """The server's writer for ``store``. On SQLite it commits through a
        :class:`~study.storage.sqlite_process.SqliteProcess` (the insert outside the server's
        GIL) and follows the store to a rescue file (holding the store's lock meanwhile);
        PostgreSQL has no file to lose, and its COPY is sent by the driver."""
        if store.kind != "sqlite":
            return cls(store.db, **kw)
        from study.storage.sqlite_process import SqliteProcess
        return cls(store.db, lock=store.lock, on_moved=store.reopen, connect=SqliteProcess(),
                   **kw)

    def submit(self, run_id: int, rows, *, copy: bool = True) -> None:
        """Queue rows for ``run_id`` (an (m, ncols) array); returns at once.

        ``copy=False`` queues the array itself: only for rows the caller never writes again
        (a live run's rows in its preallocated sample array).
        """
        if copy or not isinstance(rows, np.ndarray) or rows.ndim != 2:
            rows = np.array(rows, dtype=float, copy=True, ndmin=2)
        with self._hand_lock:
            self._handed.append(int(run_id), rows)
            self._handed_rows += len(rows)

    def event(self, kind: str, *, study_id=None, subject_id=None, run_id=None,
              detail=None) -> None:
        """Queue an audit event (timestamped now); returns at once."""
        self._q.put(("event", (kind, study_id, subject_id, run_id, detail, time.time())))

    def touch(self, subject_id: int) -> None:
        """The subject's page was heard now (their ``last_seen_at``, written with the next
        commit; an online study's abandonment reads it). Returns at once."""
        self._q.put(("touch", (int(subject_id), time.time())))

    def flush(self, timeout: float = 10.0) -> bool:
        """Block until everything submitted so far is committed; False on timeout or error."""
        ev = threading.Event()
        self._q.put(("flush", ev))
        self._wake.set()
        # After a lost database the (sticky) error names the rescue file the rows went to.
        return (ev.wait(timeout) and self._pending_rows == 0
                and (self.error is None or self.error == self.fatal))

    def status(self) -> dict:
        return {"error": self.fatal or self.error, "fatal": self.fatal is not None,
                "rescue_path": self.rescue_path, "unsaved_path": self.unsaved_path, "pending_rows": self._pending_rows + self._handed_rows,
                "committed_rows": self.committed_rows, "dropped_rows": self.dropped_rows,
                "pending_events": len(self._events), "dropped_events": self.dropped_events,
                "seconds_since_commit": time.monotonic() - self.last_commit,
                "max_buffer_rows": self.max_buffer_rows}

    def close(self, timeout: float = 10.0) -> None:
        """Commit what is queued and stop, within about ``timeout`` s whatever the database
        does; rows that still cannot be written go to ``<name>.unsaved-<UTC time>.db``."""
        t_end = time.monotonic() + timeout
        # Most of the time for the stop: it makes the last attempt and, if the database
        # still refuses, writes the rows to their own file.
        self.flush(max(0.0, timeout * 0.3))
        self._stop_deadline = t_end
        self._stop.set()
        self._q.put(("stop", None))
        self._wake.set()
        self._thread.join(max(0.0, t_end - time.monotonic()))

    def _take_handed(self) -> None:
        """Take every row submitted so far into the pending buffer (within its bound)."""
        with self._hand_lock:
            handed, n = self._handed, self._handed_rows
            self._handed, self._handed_rows = RowBuffer(), 0
        if n <= self.max_buffer_rows - self._pending_rows:
            self._pending.extend(handed)
            self._pending_rows += n
        else:
            for item in zip(handed.run_ids, handed.arrays):
                self._take(item)

    def _take(self, item) -> None:
        run_id, rows = item
        room = self.max_buffer_rows - self._pending_rows
        if len(rows) > room:
            lost = len(rows) - max(room, 0)
            self.dropped_rows += lost
            self._dropped_by_run[run_id] = self._dropped_by_run.get(run_id, 0) + lost
            if room <= 0:
                return
            rows = rows[:room]
        self._pending.append(run_id, rows)
        self._pending_rows += len(rows)

    def _commit(self, conn) -> bool:
        if not (self._pending or self._events or self._dropped_by_run or self._touches):
            self.last_commit = time.monotonic()
            return True
        d = _commit_steps(conn)
        try:
            conn.execute(d.begin)
            d.insert(conn, self._pending)
            for kind, study_id, subject_id, run_id, detail, at in self._events:
                _q.append_event(conn, kind, study_id=study_id, subject_id=subject_id,
                                run_id=run_id, detail=detail, at=at)
            for sid, at in self._touches.items():
                conn.execute("UPDATE subjects SET last_seen_at = ? WHERE id = ? AND "
                             "(last_seen_at IS NULL OR last_seen_at < ?)", (at, sid, at))
            for run_id, n in self._dropped_by_run.items():
                row = conn.execute("SELECT subject_id FROM runs WHERE id = ?", (run_id,)).fetchone()
                _q.append_event(conn, "samples_dropped", run_id=run_id,
                                subject_id=row[0] if row else None,
                                detail={"rows": n, "bound_rows": self.max_buffer_rows,
                                        "error": self.error})
            conn.execute("COMMIT")
        except d.errors as exc:
            try:
                conn.execute("ROLLBACK")
            except d.errors:
                pass
            self.error = f"cannot write samples to {describe(self.path)}: {exc}"
            # Not a lock, a full disk or a read-only file, but a file that is no longer this
            # database (overwritten in place): the same fault as a removed one.
            if type(exc) is sqlite3.DatabaseError:
                self._lost = f"the database file was changed by another program ({exc})"
            return False
        self.committed_rows += self._pending_rows
        self._pending.clear()
        self._pending_rows = 0
        self._events.clear()
        self._touches.clear()
        self._dropped_by_run.clear()
        self.error = self.fatal
        self.last_commit = time.monotonic()
        return True

    def _open(self):
        """The connection to ``self.path``, or None (the error is recorded). Never creates a
        new, empty database where the one the writer had has disappeared."""
        if self._identity is not None and file_identity(self.path) != self._identity:
            self._lost = "the database file was removed or replaced"
            return None
        try:
            conn = self._connect(self.path)
            if not self._pg:
                try:
                    conn.execute(f"PRAGMA busy_timeout={self.BUSY_MS}")
                except (sqlite3.Error, AttributeError):
                    pass
        except (sqlite3.Error, StoreError) as exc:
            self.error = f"cannot open {describe(self.path)}: {exc}"
            return None
        if self._pg:
            return conn
        if self._identity is None:
            self._identity = file_identity(self.path)
        return conn

    def _stamped(self, what: str) -> Path:
        p = self._origin
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        out = p.with_name(f"{p.name}.{what}-{stamp}.db")
        n = 1
        while out.exists():
            out, n = p.with_name(f"{p.name}.{what}-{stamp}-{n}.db"), n + 1
        return out

    def _fresh(self, path: Path) -> sqlite3.Connection:
        """A new database file with the schema, for rows whose runs' rows may be missing."""
        conn = sqlite_connect(str(path))
        migrate(conn)
        conn.execute("PRAGMA foreign_keys=OFF")
        return conn

    def _rescue(self, conn, why: str):
        """The database file is gone (see the module docstring): save everything to a new
        file and carry on there. Returns the connection to that file."""
        target = self._stamped("rescued")
        lock = self._others_lock
        got = lock.acquire(timeout=15.0) if lock is not None else False
        try:
            saved = False
            if conn is not None:
                self._commit(conn)   # the buffer first: the copy then holds it too
                try:
                    conn.execute("VACUUM INTO ?", (str(target),))
                    saved = True
                except sqlite3.Error as exc:
                    log.error("VACUUM INTO %s failed: %s", target, exc)
                    target.unlink(missing_ok=True)
                try:
                    conn.close()
                except sqlite3.Error:
                    pass
            self.path, self.rescue_path = str(target), str(target)
            new = self._fresh(target) if not saved else self._connect(str(target))
            self._identity = file_identity(str(target))
            if self._on_moved is not None:
                self._on_moved(str(target))
        finally:
            if got:
                lock.release()
        self.fatal = (f"{why}; everything recorded is saved to {target}"
                      + ("" if saved else " (the old file could not be read: only what was "
                                          "not yet written is in it)"))
        self.error = self.fatal
        log.critical("DATABASE ERROR: %s", self.fatal)
        if self.on_fatal is not None:
            try:
                self.on_fatal(self.fatal)
            except Exception as exc:  # the callback must not stop the writer
                log.error("on_fatal failed: %r", exc)
        return new

    def _save_unsaved(self) -> None:
        """At stop, rows and events the database would not take go to a file of their own."""
        if not (self._pending or self._events):
            return
        target = self._stamped("unsaved")
        try:
            conn = self._fresh(target)
            if self._commit(conn):
                self.unsaved_path = str(target)
                log.error("the database did not take the last rows; saved to %s", target)
            conn.close()
        except sqlite3.Error as exc:
            log.error("could not save the last rows to %s: %s", target, exc)

    def _run(self) -> None:
        # The writer sleeps until the next commit is due or a flush/stop is asked for; it
        # never wakes per submitted row (a wake per row at 25 Hz x N sessions made the
        # loops and this thread hand the GIL back and forth thousands of times a second).
        conn = None
        next_commit = time.monotonic() + self.flush_interval
        while True:
            self._wake.wait(max(0.0, next_commit - time.monotonic()))
            self._wake.clear()
            stop = False
            waiters = []
            while True:  # whatever is queued now, without waiting
                try:
                    kind, payload = self._q.get_nowait()
                except queue.Empty:
                    break
                if kind == "flush":
                    waiters.append(payload)
                elif kind == "stop":
                    stop = True
                elif kind == "touch":
                    sid, at = payload
                    self._touches[sid] = max(at, self._touches.get(sid, 0.0))
                elif kind == "event":
                    if len(self._events) < self.max_events:
                        self._events.append(payload)
                    else:
                        self.dropped_events += 1
            # after the queue: every row submitted before a flush or a stop was asked for
            self._take_handed()
            if waiters or stop or time.monotonic() >= next_commit:
                if stop and conn is not None and not self._pg:
                    # A shutdown must end in time whatever holds the database's lock.
                    left = (self._stop_deadline or time.monotonic() + 1) - time.monotonic()
                    try:
                        conn.execute(f"PRAGMA busy_timeout={int(max(50, min(left * 600, self.BUSY_MS)))}")
                    except sqlite3.Error:
                        pass
                if (self.fatal is None and self._identity is not None
                        and file_identity(self.path) != self._identity):
                    self._lost = "the database file was removed or replaced"
                if conn is None and self._lost is None:
                    conn = self._open()
                if conn is not None and self._lost is None and not self._commit(conn) \
                        and self._lost is None:
                    # Reopen for the next attempt: the file may come back read-write, be
                    # remounted or replaced; an old handle would keep failing.
                    try:
                        conn.close()
                    except _commit_steps(conn).errors:
                        pass
                    conn = None
                if self._lost is not None and self.fatal is None:
                    conn = self._rescue(conn, self._lost)
                    self._lost = None
                    self._commit(conn)
                next_commit = time.monotonic() + self.flush_interval
                for w in waiters:
                    w.set()
            if stop:
                if self._pending or self._events:
                    self._save_unsaved()
                if conn is not None:
                    conn.close()
                # a connect that keeps something of its own (a SqliteProcess's child)
                shutdown = getattr(self._connect, "shutdown", None)
                if shutdown is not None:
                    shutdown()
                return


class RowBuffer:
    """Sample rows waiting in the writer: run ids and row arrays in two lists.

    Not a list of ``(run_id, rows)`` pairs: a pair is a tuple, which the garbage collector
    tracks, and numbers and arrays it does not. At 250 sessions the pairs of the rows
    waiting for a commit (6,250 a second) set off a collection every 700 of them, each one
    moved the waiting pairs a generation up, and enough of them reached the oldest to bring
    on full collections of the whole server (41.7 ms at 300 sessions).

    Iterating gives ``(run_id, rows)`` in run order (stable: each run's ticks in the order
    they came), one pair at a time: a live commit's rows arrive tick by tick, one per run,
    and inserted in that order each went to another leaf of the ``(run_id, k)`` key (in run
    order the insert took 20–30 % less time in SQLite).
    """

    __slots__ = ("run_ids", "arrays")

    def __init__(self):
        self.run_ids: list[int] = []
        self.arrays: list[np.ndarray] = []

    def append(self, run_id: int, rows: np.ndarray) -> None:
        self.run_ids.append(run_id)
        self.arrays.append(rows)

    def extend(self, other: "RowBuffer") -> None:
        self.run_ids.extend(other.run_ids)
        self.arrays.extend(other.arrays)

    def clear(self) -> None:
        self.run_ids.clear()
        self.arrays.clear()

    def __len__(self) -> int:
        return len(self.run_ids)

    def ordered(self) -> tuple[list[int], list[np.ndarray]]:
        """The run ids and arrays in run order (stable), as two lists: no pair is made."""
        ids, arrays = self.run_ids, self.arrays
        order = sorted(range(len(ids)), key=ids.__getitem__)
        return [ids[i] for i in order], [arrays[i] for i in order]

    def __iter__(self):
        return zip(*self.ordered())


def _commit_steps(conn):
    """SQLite's (in this process or a :class:`~study.storage.sqlite_process.SqliteProcess`),
    or PostgreSQL's for a :class:`~study.storage.postgres.PgConn`: a PostgreSQL writer's
    unsaved rows at stop go to an SQLite file, through the same commit."""
    if isinstance(conn, sqlite3.Connection):
        return SQLITE_COMMIT
    from study.storage.sqlite_process import SQLITE_PROCESS_COMMIT, SqliteProcess
    if isinstance(conn, SqliteProcess):
        return SQLITE_PROCESS_COMMIT
    from study.storage.postgres import PG_COMMIT
    return PG_COMMIT
