"""The sample writer when the database cannot be written: read-only, full disk. Rows stay
in memory up to the bound, the error is reported, everything kept is flushed when the
database comes back, and what could not be kept is counted and written to the audit log."""
import sqlite3
import time

import numpy as np
import pytest

from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.service import create_study, enrol, load_study
from study.storage.writer import SampleWriter
from tests.polling import wait_for


@pytest.fixture
def run_db(tmp_path):
    db = str(tmp_path / "w.db")
    store = st.open_store(db)
    study = load_study(store=store, study_id=create_study(store=store, config=StudyConfig()))
    subj = enrol(store=store, study=study, code="W1")
    with store.tx() as c:
        c.execute("INSERT INTO runs (subject_id, step, kind, condition, trajectory, attempt, "
                  "status, started_at) VALUES (?, 2, 'trial', 'NC', 'step', 1, 'running', ?)",
                  (subj.id, time.time()))
        run_id = c.execute("SELECT max(id) FROM runs").fetchone()[0]
    store.close()
    return db, run_id


def rows(k0, n, ncols=len(st.SAMPLE_COLUMNS)):
    r = np.zeros((n, ncols))
    r[:, 0] = np.arange(k0, k0 + n)
    return r


def test_read_only_database_buffers_then_flushes(run_db):
    db, run_id = run_db
    state = {"ro": True}

    def connect(path):
        if state["ro"]:
            c = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False,
                                isolation_level=None)
            return c
        return st.connect(path)

    w = SampleWriter(db, flush_interval=0.1, connect=connect)
    try:
        for i in range(10):
            w.submit(run_id, rows(25 * i, 25))
        w.event("run_paused", run_id=run_id, detail={"reason": "socket"})
        assert wait_for(lambda: w.status()["error"] is not None)
        s = w.status()
        assert "readonly" in s["error"] and s["pending_rows"] == 250 and s["dropped_rows"] == 0
        assert s["pending_events"] == 1
        state["ro"] = False  # the experimenter fixes the file
        assert wait_for(lambda: w.status()["error"] is None and w.status()["pending_rows"] == 0)
        assert w.flush()
    finally:
        w.close()
    store = st.open_store(db)
    ks = st.get_samples(store=store, run_id=run_id)[:, 0].astype(int)
    kinds = [e.kind for e in st.list_events(store=store)]
    store.close()
    assert list(ks) == list(range(250))
    assert "run_paused" in kinds and "samples_dropped" not in kinds


def test_full_disk_keeps_rows_up_to_the_bound_and_reports_the_rest(run_db):
    db, run_id = run_db
    holder = {}

    def connect(path):
        c = st.connect(path)
        holder["conn"] = c
        if holder.get("full", True):
            pages = c.execute("PRAGMA page_count").fetchone()[0]
            c.execute(f"PRAGMA max_page_count = {pages}")  # the disk is full
        return c

    w = SampleWriter(db, flush_interval=0.1, connect=connect, max_buffer_rows=1000)
    try:
        for i in range(60):  # 1,500 rows against a bound of 1,000
            w.submit(run_id, rows(25 * i, 25))
        assert wait_for(lambda: w.status()["error"] is not None and
                        w.status()["pending_rows"] <= 1000 and w.status()["dropped_rows"] > 0)
        s = w.status()
        assert "full" in s["error"], s
        assert s["pending_rows"] == 1000 and s["dropped_rows"] == 500
        holder["full"] = False  # space again: the writer reopens and flushes
        assert wait_for(lambda: w.status()["error"] is None and w.status()["pending_rows"] == 0)
        assert w.flush()
        assert w.status()["committed_rows"] == 1000
    finally:
        w.close()
    store = st.open_store(db)
    ks = st.get_samples(store=store, run_id=run_id)[:, 0].astype(int)
    dropped = [e for e in st.list_events(store=store) if e.kind == "samples_dropped"]
    store.close()
    assert list(ks) == list(range(1000))  # the oldest rows kept, the newest counted as lost
    assert len(dropped) == 1
    d = dropped[0].detail
    assert d["rows"] == 500 and d["bound_rows"] == 1000 and "full" in d["error"]
    assert dropped[0].run_id == run_id


def test_rows_from_another_thread_during_commits_all_arrive_once(run_db):
    """Rows are handed over through a list the writer's thread swaps for an empty one at
    each commit (not one queue item per row): a loop thread submitting one row per tick
    while the writer commits every 10 ms and flushes are asked for from a third thread
    loses none and writes none twice."""
    import threading
    db, run_id = run_db
    w = SampleWriter(db, flush_interval=0.01)
    n = 6000
    flushes = []

    def loop_thread():
        for k in range(n):
            w.submit(run_id, rows(k, 1), copy=False)
            if k % 200 == 0:
                time.sleep(0.001)   # let the writer's thread commit mid-stream

    def flusher():
        for _ in range(5):
            flushes.append(w.flush(10.0))
            time.sleep(0.005)

    try:
        threads = [threading.Thread(target=loop_thread), threading.Thread(target=flusher)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert w.flush(10.0)
        s = w.status()
        assert s["pending_rows"] == 0 and s["committed_rows"] == n and s["dropped_rows"] == 0
    finally:
        w.close()
    assert all(flushes) and len(flushes) == 5
    store = st.open_store(db)
    ks = st.get_samples(store=store, run_id=run_id)[:, 0].astype(int)
    store.close()
    assert list(ks) == list(range(n))


def test_handing_rows_over_makes_no_object_for_the_garbage_collector(tmp_path):
    """A live run hands the writer one row a tick. Each hand-off kept a (run id, rows)
    tuple until the commit, and those tuples (6,250 a second at 250 sessions) set off the
    collector every 700 and brought on full collections of the whole server (41.7 ms at 300
    sessions). Rows waiting in the writer must not be tracked by the collector."""
    import gc
    from study.storage.writer import RowBuffer
    db = str(tmp_path / "gc.db")
    store = st.open_store(db)
    study = load_study(store=store, study_id=create_study(store=store, config=StudyConfig()))
    s = enrol(store=store, study=study, code="G1")
    run = st.create_run(store=store, subject_id=s.id, step=2, kind="trial", condition="NC",
                        trajectory="v")
    store.close()
    w = SampleWriter(db, flush_interval=60.0)
    rows = np.zeros((5000, len(st.SAMPLE_COLUMNS)))
    rows[:, 0] = np.arange(5000)
    try:
        gc.disable()
        before = gc.get_count()[0]
        for k in range(5000):
            w.submit(run.id, rows[k: k + 1], copy=False)
        grew = gc.get_count()[0] - before
    finally:
        gc.enable()
        w.close()
    assert w.status()["committed_rows"] == 5000 and w.unsaved_path is None
    assert grew < 100, f"{grew} objects for the collector from 5,000 rows"
    # and the buffer gives each run's rows in run order, each run's in the order they came
    b = RowBuffer()
    for rid, tag in [(3, "a"), (1, "b"), (3, "c"), (2, "d"), (1, "e")]:
        b.append(rid, tag)
    assert list(b) == [(1, "b"), (1, "e"), (2, "d"), (3, "a"), (3, "c")] and len(b) == 5
