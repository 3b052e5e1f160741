"""The sample writer: the 25 Hz loops hand rows to a queue and never wait; one thread owns
its own connection, batches the rows and commits at least every ``flush_interval`` seconds
(default 0.5 s), so a crash loses at most the last second.

If the database cannot be written (read-only, disk full, locked for too long), rows stay in
memory up to ``max_buffer_rows`` and the writer retries each interval; ``status()`` reports
the error, and rows past the bound are counted as dropped, never lost silently.
"""
from __future__ import annotations

import queue
import sqlite3
import threading
import time

import numpy as np

from .store import connect, insert_samples

__all__ = ["SampleWriter"]


class SampleWriter:
    def __init__(self, path: str, *, flush_interval: float = 0.5,
                 max_buffer_rows: int = 100 * 25 * 600):
        # Default bound: 10 minutes of 100 sessions at 25 Hz (1.5 M rows, ~200 MB).
        self.path = str(path)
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
        self._thread = threading.Thread(target=self._run, name="lisc-sample-writer", daemon=True)
        self._thread.start()

    def submit(self, run_id: int, rows) -> None:
        """Queue rows for ``run_id`` (an (m, ncols) array); returns at once."""
        self._q.put((int(run_id), np.array(rows, dtype=float, copy=True, ndmin=2)))

    def flush(self, timeout: float = 10.0) -> bool:
        """Block until everything submitted so far is committed; False on timeout or error."""
        ev = threading.Event()
        self._q.put(("flush", ev))
        return ev.wait(timeout) and self.error is None and self._pending_rows == 0

    def status(self) -> dict:
        return {"error": self.error, "pending_rows": self._pending_rows + self._q.qsize(),
                "committed_rows": self.committed_rows, "dropped_rows": self.dropped_rows,
                "seconds_since_commit": time.monotonic() - self.last_commit,
                "max_buffer_rows": self.max_buffer_rows}

    def close(self, timeout: float = 10.0) -> None:
        self.flush(timeout)
        self._stop.set()
        self._q.put(("stop", None))
        self._thread.join(timeout)

    def _take(self, item) -> None:
        run_id, rows = item
        room = self.max_buffer_rows - self._pending_rows
        if room <= 0:
            self.dropped_rows += len(rows)
            return
        if len(rows) > room:
            self.dropped_rows += len(rows) - room
            rows = rows[:room]
        self._pending.append((run_id, rows))
        self._pending_rows += len(rows)

    def _commit(self, conn) -> bool:
        if not self._pending:
            self.last_commit = time.monotonic()
            return True
        try:
            conn.execute("BEGIN IMMEDIATE")
            for run_id, rows in self._pending:
                insert_samples(conn, run_id, rows)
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
        self.error = None
        self.last_commit = time.monotonic()
        return True

    def _run(self) -> None:
        conn = None
        next_commit = time.monotonic() + self.flush_interval
        waiters = []
        while True:
            timeout = max(0.0, next_commit - time.monotonic())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            stop = False
            items = [] if item is None else [item]
            while items:  # this item, then whatever is already queued, without waiting
                kind, payload = items.pop()
                if kind == "flush":
                    waiters.append(payload)
                elif kind == "stop":
                    stop = True
                else:
                    self._take((kind, payload))
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    pass
            if waiters or stop or time.monotonic() >= next_commit:
                if conn is None:
                    try:
                        conn = connect(self.path)
                    except sqlite3.Error as exc:
                        self.error = f"cannot open {self.path}: {exc}"
                if conn is not None:
                    self._commit(conn)
                next_commit = time.monotonic() + self.flush_interval
                for w in waiters:
                    w.set()
                waiters = []
            if stop:
                if conn is not None:
                    conn.close()
                return
