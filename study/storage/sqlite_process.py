"""An SQLite connection held by a child process: the server's sample writer commits through
one, so the rows' insert runs outside the server's interpreter and its GIL.

Why: in the writer's thread, every statement of a commit released the GIL inside SQLite and
then waited up to a switch interval to take it back from the event loop; a commit of 3,800
rows (300 sessions) took 100–130 ms of wall time that way, and 50–70 % of the tick groups'
wakes later than 2 ms fell inside one. With the inserts switched off, the server held the
bare framework's ceiling (docs/benchmarks.md, issue 23 §1). Here the thread hands a commit's
rows over as one array (a few copies in C, the pipe's write without the GIL) and waits for
the answer, blocked in a read.

:class:`SqliteProcess` is the writer's ``connect`` and then its connection, with the
part of :class:`sqlite3.Connection` the writer uses (``execute`` with
``fetchone``/``fetchall``, ``close``) and :meth:`SqliteProcess.insert` for the rows; SQLite's errors come back as the same :mod:`sqlite3` classes with SQLite's
messages (the writer tells a file overwritten in place by ``type(exc) is DatabaseError``).
A child that has ended or cannot be started is an :class:`sqlite3.OperationalError`: the
writer keeps the rows and opens the file again at its next interval (in a new child), as
for a locked file.

The child (``python -m study.storage.sqlite_process``) opens the file with
:func:`study.storage.sqlite.connect` and inserts with the same function as an in-process
writer. It ignores SIGINT and SIGTERM, which a terminal's Ctrl-C or a service manager sends
to the whole group: the server's orderly stop still needs it for the last commit. It ends
when its input closes, which is also what the server's death (``kill -9``) does; an open
transaction then rolls back, as with a connection in the server's own process.
"""
from __future__ import annotations

import os
import pickle
import signal
import sqlite3
import struct
import subprocess
import sys

import numpy as np

from study.storage.base import CommitSteps

__all__ = ["SqliteProcess", "SQLITE_PROCESS_COMMIT"]

_HEAD = struct.Struct("!Q")

#: sqlite3's exception classes by name, for the child's errors
_ERRORS = {c.__name__: c for c in (
    sqlite3.Warning, sqlite3.Error, sqlite3.InterfaceError, sqlite3.DatabaseError,
    sqlite3.DataError, sqlite3.OperationalError, sqlite3.IntegrityError,
    sqlite3.InternalError, sqlite3.ProgrammingError, sqlite3.NotSupportedError)}


def _write(f, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(_HEAD.pack(len(data)))
    f.write(data)
    f.flush()


def _read(f):
    head = f.read(_HEAD.size)
    if len(head) < _HEAD.size:
        raise EOFError
    n, = _HEAD.unpack(head)
    data = f.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


class _Rows:
    """What ``execute`` returns: the statement's rows, as tuples."""

    def __init__(self, rows: list):
        self._rows = rows

    def fetchone(self):
        return self._rows[0] if self._rows else None

    def fetchall(self) -> list:
        return list(self._rows)


class SqliteProcess:
    """A child process holding one SQLite connection at a time: the sample writer's
    ``connect`` (``SampleWriter(path, connect=SqliteProcess())``).

    Calling it with a path opens that file in the child (closing the one open before) and
    returns the process itself, which then acts as the connection; :meth:`close` closes
    the file and keeps the child for the next open (the writer reopens after each failed
    commit, and at stop it has a fraction of a second: starting a child takes 0.2–0.3 s).
    A child that has ended is started again at the next open. :meth:`shutdown` ends it
    (the writer calls it when it stops). For one thread at a time (the writer's).
    """

    def __init__(self):
        self._proc = None
        self.path: str | None = None

    def __call__(self, path: str) -> "SqliteProcess":
        if self._proc is None or self._proc.poll() is not None:
            self._start()
        self._call("open", str(path))
        self.path = str(path)
        return self

    def _start(self) -> None:
        self._end()
        try:
            # close_fds (the default): the child must not hold the server's lock file open,
            # or the lock would outlive a killed server
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "study.storage.sqlite_process"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=-1)
        except OSError as exc:
            raise sqlite3.OperationalError(f"cannot start the writer's SQLite process: {exc}") \
                from None

    def _call(self, op: str, *args):
        p = self._proc
        if p is None:
            raise sqlite3.ProgrammingError("the writer's SQLite process is not started")
        try:
            _write(p.stdin, (op, *args))
            reply = _read(p.stdout)
        except (OSError, EOFError, ValueError):
            code = p.poll()
            raise sqlite3.OperationalError(
                "the writer's SQLite process ended" + (f" (exit code {code})" if code is not None
                                                       else "")) from None
        if reply[0] == "ok":
            return reply[1]
        _, name, message = reply
        raise _ERRORS.get(name, sqlite3.Error)(message)

    def execute(self, sql: str, params=()) -> _Rows:
        """One statement; its rows (all fetched) as tuples."""
        return _Rows(self._call("execute", sql, tuple(params)))

    def insert(self, batches) -> None:
        """Insert ``batches`` (``(run_id, rows)`` pairs in the order to insert them) inside
        the open transaction, as :func:`study.storage.sqlite._insert_batches` does."""
        # A RowBuffer's two lists, not a list of pairs: a commit's thousands of tuples,
        # alive at once, set off the collector (34 collections in a 20 s window at 200
        # sessions, up to 29.5 ms, where the in-process insert, which makes one pair at a
        # time, had none).
        if hasattr(batches, "ordered"):
            run_ids, arrays = batches.ordered()
        else:
            pairs = list(batches)
            run_ids, arrays = [r for r, _ in pairs], [a for _, a in pairs]
        if not run_ids:
            return
        ids = np.array(run_ids, dtype=np.int64)
        counts = np.fromiter(map(len, arrays), dtype=np.int64, count=len(arrays))
        data = np.concatenate(arrays, axis=0, dtype=np.float64)
        self._call("insert", ids.tobytes(), counts.tobytes(), data.tobytes(), data.shape[1])

    def close(self) -> None:
        """Close the file (an open transaction rolls back); the child stays."""
        self.path = None
        self._call("close")

    def shutdown(self, timeout: float = 10.0) -> None:
        """Close the file and end the child (killed if it has not ended within ``timeout``)."""
        p, self._proc = self._proc, None
        if p is None:
            return
        try:
            p.stdin.close()     # the child ends at the end of its input
        except OSError:
            pass
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        p.stdout.close()

    def _end(self) -> None:
        p, self._proc = self._proc, None
        if p is not None:
            p.kill()
            p.wait()
            for f in (p.stdin, p.stdout):
                try:
                    f.close()
                except OSError:
                    pass


def _insert(conn, ids: bytes, counts: bytes, data: bytes, ncols: int) -> None:
    from study.storage.sqlite import _insert_batches
    ends = np.cumsum(np.frombuffer(counts, dtype=np.int64)).tolist()
    rows = np.frombuffer(data, dtype=np.float64).reshape(-1, ncols)
    _insert_batches(conn, [(r, rows[s:e]) for r, s, e in
                           zip(np.frombuffer(ids, dtype=np.int64).tolist(), [0, *ends], ends)])


def _serve(inp, out) -> None:
    """The child's loop: one request, one answer, until the input closes."""
    from study.storage.sqlite import connect
    conn = None
    while True:
        try:
            op, *args = _read(inp)
        except EOFError:
            break
        try:
            if op == "open":
                if conn is not None:
                    conn.close()
                    conn = None
                conn = connect(args[0])
                conn.row_factory = None     # tuples: a sqlite3.Row does not pickle
                result = None
            elif op == "close":
                if conn is not None:
                    conn.close()
                conn, result = None, None
            elif conn is None:
                raise sqlite3.ProgrammingError("no database is open")
            elif op == "execute":
                result = conn.execute(*args).fetchall()
            elif op == "insert":
                result = _insert(conn, *args)
            else:
                raise sqlite3.ProgrammingError(f"unknown request {op!r}")
        except sqlite3.Error as exc:
            reply = ("err", type(exc).__name__, str(exc))
        except Exception as exc:    # a bug, not the database: reported, the child lives on
            reply = ("err", "Error", f"{type(exc).__name__}: {exc}")
        else:
            reply = ("ok", result)
        try:
            _write(out, reply)
        except OSError:     # the server has gone (killed): nobody to answer
            break
    if conn is not None:
        conn.close()     # an open transaction rolls back


def _main() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Answers go out on a private copy of stdout; anything printed goes to stderr.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    _serve(sys.stdin.buffer, out)


def _commit_insert(conn: SqliteProcess, batches) -> None:
    conn.insert(batches)


#: The sample writer's commit on a :class:`SqliteProcess`.
SQLITE_PROCESS_COMMIT = CommitSteps("BEGIN IMMEDIATE", (sqlite3.Error,), _commit_insert)

if __name__ == "__main__":
    _main()
