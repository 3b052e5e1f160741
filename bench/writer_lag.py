"""What the sample writer's thread costs the event loop's thread (issue 23 §1). Prints figures.

A stand-in for the server's loop runs in the main thread: every millisecond it wakes from a
sleep (which releases the GIL, as the loop's ``epoll`` does), submits the rows that
``--sessions`` live runs at 25 Hz submit in that millisecond (one row per run and tick, the
live runs' pattern), and makes one system call (a socket send and receive, as the loop's
sends do). Meanwhile the writer commits into SQLite every 0.5 s. The figure is the main
thread's lag: how late each wake-up got going. A thread holding the GIL delays the loop by
up to the switch interval after each of the loop's system calls (the server sets 1 ms:
``app/cli/serve.py``); ``--no-rows`` gives the same loop without the writer's work, the
machine's own floor. ``--writer process`` (what ``lisc serve`` uses on SQLite) commits
through a child process (:class:`study.storage.sqlite_process.SqliteProcess`), ``thread``
in the writer's own thread, as before Dec 22. ``--db postgresql`` commits into a throwaway
cluster of Debian's PostgreSQL (tests/pgcluster.py, fsync on) by COPY from the writer's
thread, as a ``lisc serve --db postgresql://…`` worker does.

Run: .venv/bin/python bench/writer_lag.py [--sessions 150] [--seconds 12] [--repeat 3]
         [--switch-interval 0.001] [--no-rows] [--writer process|thread] [--db postgresql]
"""
from __future__ import annotations

import argparse
import os
import platform
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.service import create_study, enrol, load_study
from study.storage.sqlite_process import SqliteProcess
from study.storage.writer import SampleWriter

TICK_S = 0.04
WAKE_S = 0.001


def study_with_runs(path: str, n: int) -> list[int]:
    """A study of ``n`` subjects, each with one running trial run; their run ids."""
    store = st.open_store(path)
    study = load_study(store=store, study_id=create_study(store=store, config=StudyConfig()))
    ids = []
    for i in range(n):
        subj = enrol(store=store, study=study, code=f"W{i:04d}")
        with store.tx() as c:
            c.execute("INSERT INTO runs (subject_id, step, kind, condition, trajectory, attempt, "
                      "status, started_at) VALUES (?, 2, 'trial', 'NC', 'step', 1, 'running', ?)",
                      (subj.id, time.time()))
            ids.append(c.execute("SELECT max(id) FROM runs").fetchone()[0])
    store.close()
    return ids


def one(n: int, seconds: float, rows: bool, writer: str = "process", cluster=None) -> dict:
    tmp = tempfile.mkdtemp(prefix="lisc-writer-lag-")
    db = os.path.join(tmp, "lisc.db") if cluster is None else cluster.new_database()
    run_ids = study_with_runs(db, n)
    n_ticks = int(seconds / TICK_S) + 2
    rng = np.random.default_rng(1)
    samples = {}
    for r in run_ids:
        a = rng.random((n_ticks, len(st.SAMPLE_COLUMNS)))
        a[:, 0] = np.arange(n_ticks)
        samples[r] = a
    w = SampleWriter(db, connect=SqliteProcess()) if writer == "process" and cluster is None \
        else SampleWriter(db)
    w.flush(30)     # the child started and the file open before the clock starts
    a, b = socket.socketpair()
    per_wake = int(round(TICK_S / WAKE_S))
    lags = []
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    i = 0
    while True:
        due = t0 + i * WAKE_S
        now = time.perf_counter()
        if now - t0 > seconds:
            break
        if now < due:
            time.sleep(due - now)
        lags.append(time.perf_counter() - due)
        if rows:
            k, slot = divmod(i, per_wake)
            for j in range(slot * n // per_wake, (slot + 1) * n // per_wake):
                r = run_ids[j]
                w.submit(r, samples[r][k:k + 1], copy=False)
        a.send(b"x")
        b.recv(16)
        i += 1
    cpu = time.process_time() - cpu0
    flushed = w.flush(30)
    w.close()
    a.close()
    b.close()
    lag = 1e3 * np.asarray(lags[int(2.0 / WAKE_S):])   # after the first 2 s
    return {"flushed": flushed, "committed": w.committed_rows,
            "p50": float(np.percentile(lag, 50)), "p99": float(np.percentile(lag, 99)),
            "p999": float(np.percentile(lag, 99.9)), "max": float(lag.max()),
            "cpu_pct": 100 * cpu / seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=150)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--switch-interval", type=float, default=0.001,
                    help="sys.setswitchinterval, s (the server's: 0.001)")
    ap.add_argument("--no-rows", action="store_true", help="the loop alone, no rows submitted")
    ap.add_argument("--writer", choices=["process", "thread"], default="process",
                    help="SQLite: commit through a child process (the server's) or in the thread")
    ap.add_argument("--db", choices=["sqlite", "postgresql"], default="sqlite",
                    help="postgresql: a throwaway cluster, COPY from the writer's thread")
    a = ap.parse_args()
    if a.sessions < 1:
        ap.error("--sessions: expected at least 1")
    sys.setswitchinterval(a.switch_interval)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {a.sessions} sessions at 25 Hz "
          f"({'no rows' if a.no_rows else f'{25 * a.sessions} rows/s'}), {a.seconds:.0f} s, "
          f"switch interval {1e3 * a.switch_interval:g} ms, "
          f"writer: {'PostgreSQL COPY, thread' if a.db == 'postgresql' else a.writer}",
          flush=True)
    cluster = None
    if a.db == "postgresql":
        from tests.pgcluster import PgCluster
        cluster = PgCluster(durable=True).start()
    try:
        for rep in range(a.repeat):
            r = one(a.sessions, a.seconds, not a.no_rows, a.writer, cluster)
            print(f"run {rep + 1}: loop lag p50 {r['p50']:.3f}  p99 {r['p99']:.3f}  p99.9 "
                  f"{r['p999']:.3f}  max {r['max']:.2f} ms; process CPU {r['cpu_pct']:.0f} %; "
                  f"{r['committed']} rows committed, flushed {r['flushed']}", flush=True)
    finally:
        if cluster is not None:
            cluster.stop()


if __name__ == "__main__":
    main()
