"""The store's integrity pieces: the v1 → v2 migration keeps every row, one process per
database (the OS lock), the writer noticing its file removed and saving everything."""
import os
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from study import storage as st
from study.storage.writer import SampleWriter


def _v1_database(path):
    c = sqlite3.connect(path, isolation_level=None)
    c.executescript(st.MIGRATIONS[1])
    c.execute("PRAGMA user_version = 1")
    c.execute("INSERT INTO studies VALUES (1, 'old', 1, '{}', NULL, '{}', '{}', 0)")
    c.execute("INSERT INTO subjects (id, study_id, code, idx, sequence_index, order_json, "
              "labels_json, trajectories_json, token, created_at) "
              "VALUES (1, 1, 'S1', 0, 0, '[]', '{}', '{}', 'tok', 0)")
    c.execute("INSERT INTO runs (id, subject_id, step, kind, condition, trajectory, attempt, "
              "status, started_at, n_samples, rmse) VALUES "
              "(7, 1, 3, 'trial', 'NC', 'step', 1, 'complete', 0, 2, 0.25)")
    v1 = [x for x in st.SAMPLE_COLUMNS if x != "view"]   # "view" came with v3
    cols = ", ".join(f'"{x}"' for x in v1)
    for k in range(2):
        c.execute(f"INSERT INTO samples (run_id, {cols}) VALUES (7, {k}"
                  + ", 0" * (len(v1) - 1) + ")")
    c.close()


def test_v1_database_migrates_with_every_row(tmp_path):
    db = str(tmp_path / "v1.db")
    _v1_database(db)
    store = st.open_store(db)
    try:
        assert store.conn.execute("PRAGMA user_version").fetchone()[0] == st.SCHEMA_VERSION
        run = st.get_run(store=store, run_id=7)
        assert (run.status, run.n_samples, run.rmse) == ("complete", 2, 0.25)
        assert set(run.quality()) == set(st.RUN_QUALITY)
        samples = st.get_samples(store=store, run_id=7)
        assert len(samples) == 2
        # v3's view column: unknown for samples recorded before it
        assert np.isnan(samples[:, st.SAMPLE_COLUMNS.index("view")]).all()
        assert store.conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert store.conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        # the new status is allowed, the old CHECK still refuses nonsense
        with store.tx() as c:
            c.execute("UPDATE runs SET status = 'invalid' WHERE id = 7")
        with pytest.raises(sqlite3.IntegrityError):
            with store.tx() as c:
                c.execute("UPDATE runs SET status = 'whatever' WHERE id = 7")
    finally:
        store.close()


def test_one_process_per_database(tmp_path):
    db = str(tmp_path / "a.db")
    lock = st.lock_database(db)
    code = ("import sys\nfrom study import storage as st\n"
            f"try:\n    st.lock_database({db!r})\nexcept st.DatabaseInUse as e:\n"
            "    print(e)\n    sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 3
    assert r.stdout.strip() == f"database {db} is in use by another lisc server (pid {os.getpid()})"
    lock.release()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_lock_follows_the_file_not_its_name(tmp_path):
    """A symlink and a hard link to a locked database are refused (issue 22 §7: a second
    server on a symlink marked the first one's live run interrupted; on a hard link it
    wrote its own WAL)."""
    db = tmp_path / "a.db"
    st.open_store(str(db)).close()
    (tmp_path / "sym.db").symlink_to(db)
    os.link(db, tmp_path / "hard.db")
    other = tmp_path / "sub"
    other.mkdir()
    os.link(db, other / "a.db")      # the same name in another folder: its .lock is elsewhere
    lock = st.lock_database(str(db))
    try:
        for alias in ("sym.db", "hard.db", "sub/a.db"):
            p = str(tmp_path / alias)
            code = ("import sys\nfrom study import storage as st\n"
                    f"try:\n    st.lock_database({p!r})\nexcept st.DatabaseInUse as e:\n"
                    "    print(e)\n    sys.exit(3)\n")
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
            assert r.returncode == 3, (alias, r.stdout, r.stderr)
            assert r.stdout.startswith(f"database {p} is in use by another lisc server")
            assert f"pid {os.getpid()}" in r.stdout, r.stdout
    finally:
        lock.release()
    st.lock_database(str(tmp_path / "hard.db")).release()   # free again once released


def test_writer_notices_a_removed_file_and_saves_everything(tmp_path):
    db = str(tmp_path / "w.db")
    store = st.open_store(db)
    with store.tx() as c:
        c.execute("INSERT INTO studies (id, name, seed, config_json, config_toml, controllers_json, "
                  "params_json, created_at) VALUES (1, 'x', 1, '{}', NULL, '{}', '{}', 0)")
        c.execute("INSERT INTO subjects (id, study_id, code, idx, sequence_index, order_json, "
                  "labels_json, trajectories_json, token, created_at) "
                  "VALUES (1, 1, 'S1', 0, 0, '[]', '{}', '{}', 'tok', 0)")
        c.execute("INSERT INTO runs (id, subject_id, step, kind, condition, trajectory, "
                  "attempt, status, started_at) VALUES (1, 1, 2, 'familiarisation', NULL, "
                  "'step', 1, 'running', 0)")
    fatal = []
    w = SampleWriter(db, flush_interval=0.05, lock=store.lock, on_moved=store.reopen,
                     on_fatal=fatal.append)
    rows = np.zeros((50, len(st.SAMPLE_COLUMNS)))
    rows[:, 0] = np.arange(50)
    try:
        w.submit(1, rows[:25])
        assert w.flush()
        os.unlink(db)
        t0 = time.monotonic()
        w.submit(1, rows[25:])
        while not fatal and time.monotonic() - t0 < 5:
            time.sleep(0.02)
        detect = time.monotonic() - t0
        assert fatal and detect < 1.0
        assert w.flush()
        # the store follows: a protocol write after the loss lands in the rescue file
        st.finish_run(store=store, run_id=1, status="interrupted", n_samples=50, reason="x")
    finally:
        w.close()
    rescue = w.status()["rescue_path"]
    assert rescue and os.path.dirname(rescue) == str(tmp_path) and rescue in fatal[0]
    assert fatal[0].startswith("the database file was removed or replaced")
    assert not os.path.exists(db)              # no new, empty database at the old path
    store.close()
    s2 = st.open_store(rescue)
    ks = st.get_samples(store=s2, run_id=1)[:, 0].astype(int).tolist()
    assert ks == list(range(50))
    assert st.get_run(store=s2, run_id=1).status == "interrupted"
    s2.close()


def test_hashing_the_database_for_a_report_keeps_the_servers_locks(tmp_path):
    """The report hashes the database file. Done by opening the file in the server's own
    process, it dropped SQLite's POSIX locks there (closing any descriptor of a file drops
    them all): the next program to open and close the database took itself for the last
    user and deleted the WAL under the server, so what the server wrote next was lost to
    everyone else (found by issue 22's security tests)."""
    from study.outputs.report import _db_sha256
    db = str(tmp_path / "h.db")
    store = st.open_store(db)
    try:
        st.log_event(store=store, kind="before_report")
        digest = _db_sha256(store)
        assert len(digest) == 64
        code = ("import sys\nfrom study import storage as st\n"
                "s = st.open_store(sys.argv[1])\n"
                "print(','.join(e.kind for e in st.list_events(store=s)))\ns.close()\n")
        # another program (lisc analyze, a backup) opens and closes the database
        subprocess.run([sys.executable, "-c", code, db], check=True, capture_output=True)
        st.log_event(store=store, kind="after_report")
        r = subprocess.run([sys.executable, "-c", code, db], check=True, capture_output=True,
                           text=True)
        assert r.stdout.strip().split(",")[-2:] == ["before_report", "after_report"], r.stdout
    finally:
        store.close()


def test_a_transaction_that_cannot_begin_leaves_the_store_usable(tmp_path):
    """A BEGIN refused by a lock past the busy timeout kept the store's lock: every later
    request of the server (the dashboard's too) hung for good, after one Start pressed
    while another program held the database (found by tests/app/test_page_errors.py)."""
    import sqlite3
    import threading
    store = st.open_store(str(tmp_path / "busy.db"))
    other = sqlite3.connect(str(tmp_path / "busy.db"), isolation_level=None)
    try:
        store.conn.execute("PRAGMA busy_timeout = 50")
        other.execute("BEGIN EXCLUSIVE")
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            st.log_event(store=store, kind="probe")
        other.execute("ROLLBACK")
        done = threading.Event()
        t = threading.Thread(target=lambda: (st.log_event(store=store, kind="probe"),
                                             done.set()), daemon=True)
        t.start()
        assert done.wait(5), "the store's lock was left held"
        assert [e.kind for e in st.list_events(store=store)] == ["probe"]
    finally:
        other.close()
        store.close(timeout=1)


def test_the_stored_schema_is_written_out_and_matches_the_loops_record(tmp_path):
    """The schema is history, not derived from the code of the day (issue 25): the samples
    table a fresh database gets is the written-out v1 columns plus each migration's, and
    the closed loop's record has exactly those columns in that order (a new column in
    ``controllers.loop.COLUMNS`` fails here until a migration adds it)."""
    from controllers.loop import COLUMNS
    from study.storage import migrations
    src = open(migrations.__file__).read()
    assert "from controllers" not in src and "import controllers" not in src
    assert tuple(COLUMNS) == st.SAMPLE_COLUMNS
    store = st.open_store(str(tmp_path / "s.db"))
    try:
        with store.lock:
            cols = [r[1] for r in store.conn.execute("PRAGMA table_info(samples)")]
    finally:
        store.close()
    assert cols == ["run_id", *st.SAMPLE_COLUMNS]
