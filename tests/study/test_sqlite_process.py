"""The server's sample writer commits through a child process (issue 23 §1):
:class:`study.storage.sqlite_process.SqliteProcess`. The rows arrive bit for bit, SQLite's
errors keep their classes, and a child that dies, is sent Ctrl-C or outlives its server
loses nothing and leaves nothing behind."""
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.service import create_study, enrol, load_study
from study.storage.sqlite_process import SqliteProcess
from study.storage.writer import SampleWriter
from tests.polling import wait_for


@pytest.fixture
def runs(tmp_path):
    """An SQLite study with three running runs: (store, [run ids])."""
    store = st.open_store(str(tmp_path / "p.db"))
    study = load_study(store=store, study_id=create_study(store=store, config=StudyConfig()))
    ids = []
    for i in range(3):
        s = enrol(store=store, study=study, code=f"P{i}")
        ids.append(st.create_run(store=store, subject_id=s.id, step=2, kind="trial",
                                 condition="LISC", trajectory="v").id)
    yield store, ids
    store.close()


def _rows(n, seed):
    r = np.random.default_rng(seed).normal(size=(n, len(st.SAMPLE_COLUMNS))) * 1e3
    r[:, 0] = np.arange(n)
    r[3 % n, -1] = np.nan
    return r


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead too (its parent has not reaped it yet)
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_server_s_writer_commits_through_a_child_and_reads_back_bit_for_bit(runs):
    store, ids = runs
    want = {rid: _rows(n, rid) for rid, n in zip(ids, (401, 1, 57))}
    w = SampleWriter.for_server(store, flush_interval=0.05)
    try:
        for k in range(401):        # one row per run and tick, interleaved, as live runs do
            for rid in reversed(ids):
                if k < len(want[rid]):
                    w.submit(rid, want[rid][k:k + 1], copy=False)
        w.event("run_paused", subject_id=None, run_id=ids[0], detail={"reason": "x"})
        assert w.flush() and w.status()["error"] is None
        child = w._connect._proc.pid
        assert child != os.getpid() and _alive(child)
        # the rows were not written by this process: its own connection to the file is the
        # store's, and the writer's connection is the child's
        assert isinstance(w._connect, SqliteProcess)
    finally:
        w.close()
    assert wait_for(lambda: not _alive(child)), "the child outlived the writer's close"
    for rid, rows in want.items():
        got = st.get_samples(store=store, run_id=rid)
        assert np.array_equal(got, rows, equal_nan=True), rid
    assert [e.kind for e in st.list_events(store=store, run_id=ids[0])][-1] == "run_paused"


def test_sqlite_s_errors_come_back_with_their_class(tmp_path):
    p = SqliteProcess()
    try:
        conn = p(str(tmp_path / "e.db"))
        conn.execute("CREATE TABLE t (a INTEGER PRIMARY KEY)")
        conn.execute("INSERT INTO t VALUES (?)", (1,))
        assert conn.execute("SELECT a FROM t").fetchone() == (1,)
        with pytest.raises(sqlite3.IntegrityError, match="UNIQUE"):
            conn.execute("INSERT INTO t VALUES (?)", (1,))
        with pytest.raises(sqlite3.OperationalError, match="no such table"):
            conn.execute("SELECT * FROM missing_table")
        conn.close()
        with pytest.raises(sqlite3.ProgrammingError, match="no database is open"):
            conn.execute("SELECT 1")
        # a file that is not a database: DatabaseError itself (the writer's "overwritten")
        bad = tmp_path / "junk.db"
        bad.write_bytes(b"not a database at all" * 200)
        with pytest.raises(sqlite3.DatabaseError) as e:
            p(str(bad))
        assert type(e.value) is sqlite3.DatabaseError
        # the same child opens the next file
        assert p(str(tmp_path / "e.db")).execute("SELECT count(*) FROM t").fetchone() == (1,)
    finally:
        p.shutdown()


def test_a_killed_child_loses_no_row_and_the_writer_starts_another(runs):
    store, ids = runs
    rid = ids[0]
    rows = _rows(300, 7)
    w = SampleWriter.for_server(store, flush_interval=0.1)
    try:
        w.submit(rid, rows[:100])
        assert w.flush()
        first = w._connect._proc.pid
        os.kill(first, signal.SIGKILL)
        assert wait_for(lambda: not _alive(first))
        w.submit(rid, rows[100:200])
        # the commit after the kill fails (reported, rows kept), the next one opens a child
        assert wait_for(lambda: w.status()["error"] is not None
                     or w.status()["committed_rows"] == 200, 5)
        w.submit(rid, rows[200:])
        assert wait_for(lambda: w.status()["committed_rows"] == 300, 10), w.status()
        assert w.status()["error"] is None and w.status()["dropped_rows"] == 0
        assert w._connect._proc.pid != first
    finally:
        w.close()
    assert np.array_equal(st.get_samples(store=store, run_id=rid), rows, equal_nan=True)


def test_ctrl_c_to_the_group_leaves_the_child_to_commit_the_last_rows(runs):
    """A terminal's Ctrl-C (SIGINT) and a service manager's SIGTERM reach every process of
    the group; the child ignores both, so the server's stop still commits through it."""
    store, ids = runs
    rows = _rows(50, 3)
    w = SampleWriter.for_server(store, flush_interval=60.0)
    try:
        w.submit(ids[1], rows[:10])
        assert w.flush()
        child = w._connect._proc.pid
        os.kill(child, signal.SIGINT)
        os.kill(child, signal.SIGTERM)
        time.sleep(0.3)
        assert _alive(child)
        w.submit(ids[1], rows[10:])
    finally:
        w.close()      # the last commit, through the same child
    assert w.status()["error"] is None and w.unsaved_path is None
    assert np.array_equal(st.get_samples(store=store, run_id=ids[1]), rows, equal_nan=True)


def test_the_child_ends_with_its_server_and_rolls_back_what_was_not_committed(tmp_path):
    """``kill -9`` of the server: the child's input closes, its open transaction rolls back
    and it ends (no orphan holding the database)."""
    db = tmp_path / "k.db"
    script = textwrap.dedent(f"""
        import sys, time
        from study.storage.sqlite_process import SqliteProcess
        p = SqliteProcess()
        c = p({str(db)!r})
        c.execute("CREATE TABLE t (a)")
        c.execute("BEGIN IMMEDIATE")
        c.execute("INSERT INTO t VALUES (1)")
        print(p._proc.pid, flush=True)
        time.sleep(60)
    """)
    server = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              text=True)
    try:
        child = int(server.stdout.readline())
        assert _alive(child)
        server.kill()
        server.wait()
        assert wait_for(lambda: not _alive(child), 5), "the child outlived its server"
    finally:
        server.kill()
        server.wait()
        server.stdout.close()
    conn = sqlite3.connect(str(db), timeout=1)
    try:
        # not locked (the write lock went with the child) and the insert rolled back
        conn.execute("BEGIN IMMEDIATE")
        assert conn.execute("SELECT count(*) FROM t").fetchone() == (0,)
        conn.execute("ROLLBACK")
    finally:
        conn.close()


def test_a_commit_through_the_child_sets_off_no_collection(runs):
    """A live commit hands thousands of one-row batches over; they go to the child as two
    arrays, without a (run id, rows) pair each, which the collector would count (a commit
    of 5,000 pairs alive at once is seven generation-0 collections, and their survivors
    climb towards the full collections of the whole server)."""
    import gc
    store, ids = runs
    rows = _rows(5000, 11)
    w = SampleWriter.for_server(store, flush_interval=60.0)
    seen = []

    def count(phase, info):
        if phase == "start":
            seen.append(info["generation"])
    try:
        assert w.flush()       # the child started and the file open
        for k in range(5000):
            w.submit(ids[k % 3], rows[k:k + 1], copy=False)
        gc.collect()
        gc.callbacks.append(count)
        try:
            assert w.flush(30)
        finally:
            gc.callbacks.remove(count)
    finally:
        w.close()
    assert len(seen) <= 1, seen
    assert sum(len(st.get_samples(store=store, run_id=r)) for r in ids) == 5000
