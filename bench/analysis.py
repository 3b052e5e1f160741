"""Benchmark of the analysis, the report and the sample writer (issue 4). Prints figures.

Run: .venv/bin/python bench/analysis.py
Targets: analyze + report for 16 subjects < 5 s and for 1,000 subjects < 60 s (their runs
and answers generated directly, not simulated); the writer sustains ≥ 100 sessions at
25 Hz (2,500 rows/s).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.loop import COLUMNS
from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.steps import steps
from study.protocol.service import create_study, enrol, load_study
from study.storage.writer import SampleWriter


def cli(*args):
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app.cli", *args], check=True, capture_output=True)
    return time.perf_counter() - t0


def synthetic_db(path, n, rng):
    """n subjects with complete runs and answers written straight into the store."""
    store = st.open_store(path)
    sid = create_study(store=store, config=StudyConfig())
    study = load_study(store=store, study_id=sid)
    means = {"NC": 0.50, "FISC": 0.33, "LISC": 0.35}
    for i in range(n):
        s = enrol(store=store, study=study, code=f"S{i:05d}")
        skill = rng.normal(0, 0.15)
        with store.tx() as c:
            for k, step in enumerate(steps(s)):
                if step.kind == "run":
                    rmse = max(0.05, means[step.condition] + skill + rng.normal(0, 0.08))
                    c.execute("INSERT INTO runs (subject_id, step, kind, condition, trajectory, "
                              "attempt, status, started_at, ended_at, n_samples, rmse) VALUES "
                              "(?,?,?,?,?,1,'complete',0,0,2500,?)",
                              (s.id, k, "trial", step.condition, step.trajectory, rmse))
                elif step.kind == "questionnaire":
                    base = {"NC": 4.5, "FISC": 7.5, "LISC": 7.0}[step.condition]
                    ans = {q: int(np.clip(round(base + rng.normal(0, 1.5)), 0, 10))
                           for q in ("Q1", "Q2", "Q3")}
                    c.execute("INSERT INTO questionnaires (subject_id, condition, answers_json, "
                              "notes, submitted_at) VALUES (?,?,?,'',0)",
                              (s.id, step.condition, json.dumps(ans)))
            c.execute("UPDATE subjects SET step = ? WHERE id = ?", (len(steps(s)) - 1, s.id))
    store.close()


def writer_rate(path, seconds=5.0):
    store = st.open_store(path)
    sid = create_study(store=store, config=StudyConfig())
    study = load_study(store=store, study_id=sid)
    runs = []
    for i in range(100):
        s = enrol(store=store, study=study, code=f"W{i}")
        study.protocol.consent(s.id)
        study.protocol.instructions_done(s.id)
        runs.append(study.protocol.start_run(s.id)[0].id)
    w = SampleWriter(path)
    row = np.zeros((1, len(COLUMNS)))
    t0 = time.perf_counter()
    k = 0
    submit_max = 0.0
    while time.perf_counter() - t0 < seconds:
        row[0, 0] = k
        for r in runs:
            ts = time.perf_counter()
            w.submit(r, row)
            submit_max = max(submit_max, time.perf_counter() - ts)
        k += 1
    produced = k * len(runs)
    w.flush(120)
    el = time.perf_counter() - t0
    w.close()
    store.close()
    return produced / el, produced, submit_max


def main():
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as d:
        db16 = os.path.join(d, "p16.db")
        t = cli("pilot", "--subjects", "16", "--db", db16, "--json")
        print(f"lisc pilot --subjects 16 --db (simulated, into SQLite): {t:.1f} s")
        ta = cli("analyze", "--db", db16, "--json")
        tr = cli("report", "--db", db16, "--out", os.path.join(d, "r16.html"))
        print(f"16 subjects:    lisc analyze {ta:.2f} s, lisc report {tr:.2f} s (new processes, "
              f"imports included)   target < 5 s")
        db1k = os.path.join(d, "p1000.db")
        t0 = time.perf_counter()
        synthetic_db(db1k, 1000, np.random.default_rng(0))
        print(f"1,000 synthetic subjects written in {time.perf_counter() - t0:.1f} s")
        ta = cli("analyze", "--db", db1k, "--json")
        tr = cli("report", "--db", db1k, "--out", os.path.join(d, "r1k.html"))
        print(f"1,000 subjects: lisc analyze {ta:.2f} s, lisc report {tr:.2f} s   target < 60 s")
        rate, n, smax = writer_rate(os.path.join(d, "w.db"))
        print(f"sample writer: {rate:,.0f} rows/s sustained ({n:,} rows from 100 runs, "
              f"flushed); = {rate / 25:,.0f} sessions at 25 Hz   target ≥ 100; "
              f"longest submit() {smax * 1e6:.0f} µs")


if __name__ == "__main__":
    main()
