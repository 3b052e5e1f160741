"""Sample ingest of the writer into SQLite and into PostgreSQL (issue 23 §2, §6). Prints
figures.

Run: .venv/bin/python bench/ingest.py [--rows 1000000]
PostgreSQL is a throwaway cluster of Debian's server on this machine (tests/pgcluster.py;
``make test`` installs it), fsync on, as a study's server would run it.

What is measured: 100 live runs each hand the writer one row per tick, ``--rows`` rows in
all (under the writer's 1.5 M-row bound), as fast as the producer can (so the figure is the
writer's ceiling, not 25 Hz); then it waits until everything is committed. rows/s = rows
committed / the time from the first row to the last commit. One live
session makes 25 rows/s; the headroom is the ceiling over the rows 100 sessions make
(2,500/s). The writer commits every 0.5 s: one transaction (and on PostgreSQL one COPY) per
commit. Then ``lisc db copy`` of the result in each direction, with its verification.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from study import storage as st  # noqa: E402
from study.protocol.config import StudyConfig  # noqa: E402
from study.protocol.service import create_study, enrol, load_study  # noqa: E402
from study.storage.copy import copy_database  # noqa: E402
from study.storage.writer import SampleWriter  # noqa: E402


def live_runs(db: str, n: int = 100) -> list:
    store = st.open_store(db)
    study = load_study(store=store, study_id=create_study(store=store, config=StudyConfig()))
    runs = []
    for i in range(n):
        s = enrol(store=store, study=study, code=f"W{i}")
        study.protocol.consent(s.id)
        study.protocol.instructions_done(s.id)
        runs.append(study.protocol.start_run(s.id)[0].id)
    store.close()
    return runs


def ingest(db: str, rows: int) -> dict:
    runs = live_runs(db)
    w = SampleWriter(db)
    row = np.random.default_rng(0).normal(size=(1, len(st.SAMPLE_COLUMNS)))
    t0 = time.perf_counter()
    submit_max = 0.0
    for k in range(rows // len(runs)):
        row[0, 0] = k
        for r in runs:
            ts = time.perf_counter()
            w.submit(r, row)
            submit_max = max(submit_max, time.perf_counter() - ts)
    produced = (rows // len(runs)) * len(runs)
    ok = w.flush(300)
    elapsed = time.perf_counter() - t0
    status = w.status()
    w.close()
    assert ok and status["error"] is None and status["committed_rows"] == produced, status
    return {"rows": produced, "s": elapsed, "rows_per_s": produced / elapsed,
            "submit_max_us": submit_max * 1e6}


def copy_time(src_db: str, dst_db: str) -> tuple:
    src, dst = st.open_store(src_db), st.open_store(dst_db)
    try:
        t0 = time.perf_counter()
        res = copy_database(src, dst)
        return time.perf_counter() - t0, res
    finally:
        src.close()
        dst.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    a = ap.parse_args()
    from tests.pgcluster import PgCluster
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M')}")
    cluster = PgCluster(durable=True)
    cluster.start()
    try:
        with tempfile.TemporaryDirectory() as d:
            results = {}
            for name, db in (("SQLite (WAL, synchronous=NORMAL)", os.path.join(d, "w.db")),
                             ("PostgreSQL (COPY, one per commit)", cluster.new_database())):
                r = ingest(db, a.rows)
                results[name] = (db, r)
                print(f"{name:36s} {r['rows']:>9,d} rows in {r['s']:5.1f} s = "
                      f"{r['rows_per_s']:>9,.0f} rows/s  (headroom {r['rows_per_s'] / 2500:5.1f}"
                      f" x 100 sessions; submit max {r['submit_max_us']:.0f} µs)")
            (lite, rl), (pg, rp) = results.values()
            import psycopg
            with psycopg.connect(pg) as c:
                size = c.execute("SELECT pg_total_relation_size('samples')").fetchone()[0]
            per_row = size / rp["rows"]
            print(f"PostgreSQL disk: {per_row:.0f} B per sample row (table and index) = "
                  f"{per_row * 25 * 3600 / 1e6:.1f} MB per subject-hour driven (25 rows/s); "
                  f"SQLite file: {os.path.getsize(lite) / rl['rows']:.0f} B per row")
            t, res = copy_time(pg, os.path.join(d, "back.db"))
            n = rp["rows"]
            print(f"lisc db copy PostgreSQL → SQLite: {n:,d} samples in {t:.1f} s "
                  f"({n / t:,.0f} rows/s), verified: {res.verified}")
            t, res = copy_time(lite, cluster.new_database())
            n = rl["rows"]
            print(f"lisc db copy SQLite → PostgreSQL: {n:,d} samples in {t:.1f} s "
                  f"({n / t:,.0f} rows/s), verified: {res.verified}")
    finally:
        cluster.stop()


if __name__ == "__main__":
    main()
