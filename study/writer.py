"""The sample writer: the 25 Hz loops hand rows to a queue and never wait; one thread owns
its own connection, batches the rows and commits at least every ``flush_interval`` seconds
(default 0.5 s), so a crash loses at most the last second.

If the database cannot be written (read-only, disk full, locked for too long), rows stay in
memory up to ``max_buffer_rows`` and the writer retries each interval; ``status()`` reports
the error, and rows past the bound are counted as dropped, never lost silently: once the
database takes writes again, each run's dropped rows are written to the audit log
(``samples_dropped``, with the count and the error).

Audit events raised on the server's event loop (pauses, sockets, rejected messages) go
through the same queue (:meth:`event`), so the loop never waits on a locked database.
"""
from __future__ import annotations

import queue
import sqlite3
import threading
import time

import numpy as np

from . import store as _store
from .store import connect, insert_samples

__all__ = ["SampleWriter"]


class SampleWriter:
    def __init__(self, path: str, *, flush_interval: float = 0.5,
                 max_buffer_rows: int = 100 * 25 * 600, connect=connect,
                 max_events: int = 100_000):
        # Default bound: 10 minutes of 100 sessions at 25 Hz (1.5 M rows, ~200 MB).
        self.path = str(path)
        self._connect = connect          # path -> sqlite3.Connection (tests inject faults)
        self.max_events = int(max_events)
        self._events: list = []          # audit events not yet committed
        self.dropped_events = 0
        self._dropped_by_run: dict = {}  # run id -> rows dropped, not yet in the audit log
        self.flush_interval = float(flush_interval)
        self.max_buffer_rows = int(max_buffer_rows)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: list = []       # [(run_id, ndarray)] not yet committed
        self._pending_rows = 0
        self.committed_rows = 0
        self.dropped_rows = 0
        self.error: str | None = None
        self.last_commit = time.monotonic()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lisc-sample-writer", daemon=True)
        self._thread.start()

    def submit(self, run_id: int, rows, *, copy: bool = True) -> None:
        """Queue rows for ``run_id`` (an (m, ncols) array); returns at once.

        ``copy=False`` queues the array itself: only for rows the caller never writes again
        (a live run's rows in its preallocated sample array).
        """
        if copy or not isinstance(rows, np.ndarray) or rows.ndim != 2:
            rows = np.array(rows, dtype=float, copy=True, ndmin=2)
        self._q.put((int(run_id), rows))

    def event(self, kind: str, *, study_id=None, subject_id=None, run_id=None,
              detail=None) -> None:
        """Queue an audit event (timestamped now); returns at once."""
        self._q.put(("event", (kind, study_id, subject_id, run_id, detail, time.time())))

    def flush(self, timeout: float = 10.0) -> bool:
        """Block until everything submitted so far is committed; False on timeout or error."""
        ev = threading.Event()
        self._q.put(("flush", ev))
        self._wake.set()
        return ev.wait(timeout) and self.error is None and self._pending_rows == 0

    def status(self) -> dict:
        return {"error": self.error, "pending_rows": self._pending_rows + self._q.qsize(),
                "committed_rows": self.committed_rows, "dropped_rows": self.dropped_rows,
                "pending_events": len(self._events), "dropped_events": self.dropped_events,
                "seconds_since_commit": time.monotonic() - self.last_commit,
                "max_buffer_rows": self.max_buffer_rows}

    def close(self, timeout: float = 10.0) -> None:
        self.flush(timeout)
        self._stop.set()
        self._q.put(("stop", None))
        self._wake.set()
        self._thread.join(timeout)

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
        self._pending.append((run_id, rows))
        self._pending_rows += len(rows)

    def _commit(self, conn) -> bool:
        if not (self._pending or self._events or self._dropped_by_run):
            self.last_commit = time.monotonic()
            return True
        try:
            conn.execute("BEGIN IMMEDIATE")
            for run_id, rows in self._pending:
                insert_samples(conn, run_id, rows)
            for kind, study_id, subject_id, run_id, detail, at in self._events:
                _store._event(conn, kind, study_id=study_id, subject_id=subject_id,
                              run_id=run_id, detail=detail, at=at)
            for run_id, n in self._dropped_by_run.items():
                row = conn.execute("SELECT subject_id FROM runs WHERE id = ?", (run_id,)).fetchone()
                _store._event(conn, "samples_dropped", run_id=run_id,
                              subject_id=row[0] if row else None,
                              detail={"rows": n, "bound_rows": self.max_buffer_rows,
                                      "error": self.error})
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            self.error = f"cannot write samples to {self.path}: {exc}"
            return False
        self.committed_rows += self._pending_rows
        self._pending.clear()
        self._pending_rows = 0
        self._events.clear()
        self._dropped_by_run.clear()
        self.error = None
        self.last_commit = time.monotonic()
        return True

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
                elif kind == "event":
                    if len(self._events) < self.max_events:
                        self._events.append(payload)
                    else:
                        self.dropped_events += 1
                else:
                    self._take((kind, payload))
            if waiters or stop or time.monotonic() >= next_commit:
                if conn is None:
                    try:
                        conn = self._connect(self.path)
                    except sqlite3.Error as exc:
                        self.error = f"cannot open {self.path}: {exc}"
                if conn is not None and not self._commit(conn):
                    # Reopen for the next attempt: the file may come back read-write, be
                    # remounted or replaced; an old handle would keep failing.
                    try:
                        conn.close()
                    except sqlite3.Error:
                        pass
                    conn = None
                next_commit = time.monotonic() + self.flush_interval
                for w in waiters:
                    w.set()
            if stop:
                if conn is not None:
                    conn.close()
                return
