"""Fault benchmark (issues 6 and 10): kill -9 of `lisc serve` mid-run at random moments, then
a restart on the same database; then a silent input stall, a second server on the same
database, the database file removed and replaced under the server, and SIGTERM with and
without the 3D view. Prints figures; the same scenarios are pytest tests
(tests/app/test_faults.py, tests/app/test_integrity.py), which assert them.

Per repeat: the samples lost that were older than one second before the kill (target 0), and
whether the subject resumed correctly: the run marked interrupted, the subject's page at the
same run with the same label and plan, a new attempt of the same condition and trajectory
started (target 20/20).

Run: .venv/bin/python bench/faults.py [--repeats 20] [--seed 0]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.app.faults import kill_cycle
from tests.app.integrity import (lost_database_case, sigterm_case,
                                 sigterm_locked_case, stall_case, two_servers_case)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats-other", type=int, default=3,
                    help="repeats of each of the other scenarios")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    lost, ok, t0 = [], 0, time.time()
    for i in range(a.repeats):
        at = float(rng.uniform(0.1, 12.0))  # into the first condition run, in s
        with tempfile.TemporaryDirectory() as d:
            r = kill_cycle(Path(d), at, code=f"K{i:02d}")
        lost.append(r["lost_beyond_last_second"])
        ok += r["resumed"]
        bad = [k for k, v in r["checks"].items() if not v]
        print(f"{i + 1:2d}  kill at {at:5.2f} s  ticks seen {r['k_seen']:4d}  in db {r['in_db']:4d}"
              f"  lost beyond the last second {r['lost_beyond_last_second']}"
              f"  resumed {'yes' if r['resumed'] else 'NO ' + ','.join(bad)}", flush=True)
    print(f"samples lost beyond the last second: total {sum(lost)}, max {max(lost)} "
          f"(target 0); resumes {ok}/{a.repeats} (target {a.repeats}/{a.repeats}); "
          f"{time.time() - t0:.0f} s")
    others(a.repeats_other)


def _tmp(fn, *args, **kw):
    with tempfile.TemporaryDirectory() as d:
        return fn(Path(d), *args, **kw)


def others(n: int) -> None:
    print("\n# silent input stall of 2 s mid-run (input_timeout_s 0.5)")
    for i in range(n):
        r = _tmp(stall_case, 2.0)
        run = r["run"]
        print(f"{i + 1}  paused after {r['t_pause_s'] * 1000:.0f} ms of silence "
              f"(reason {r['paused']['paused_for']}, dashboard {r['dashboard']['paused_for']}); "
              f"resumed {r['t_resume_s']:.2f} s after input returned; run {run['status']}: "
              f"{run['stale_samples']} stale of {run['n_samples']} samples, paused "
              f"{run['paused_s']:.2f} s", flush=True)
    print("\n# a second `lisc serve` on the same database, then kill -9 of the first and restart")
    for i in range(n):
        r = _tmp(two_servers_case)
        print(f"{i + 1}  second server: exit {r['second_rc']} after {r['second_s']:.2f} s: "
              f"{r['second_err'].strip()!r}; first alive {r['first_alive']}, still ticking "
              f"{r['still_ticking']}, its run {[x['status'] for x in r['runs_after_second']]}; "
              f"restart after kill -9: up in {r['restart_s']:.2f} s, run "
              f"{[x['status'] for x in r['runs_after_restart']]}", flush=True)
    for how in ("removed", "replaced"):
        print(f"\n# the database file {how} under a running server")
        for i in range(n):
            r = _tmp(lost_database_case, how)
            seen = int(round(r["last_t"] / 0.04))
            print(f"{i + 1}  detected after {r['detect_s']:.2f} s, run paused after "
                  f"{r['t_pause_s']:.2f} s ({r['paused_for']}); new subject -> "
                  f"{r['add_subject'][0]}; SIGTERM exit {r['rc']} in {r['sigterm_s']:.2f} s; "
                  f"rescue file holds {len(r['ks'])} samples, contiguous "
                  f"{r['ks'] == list(range(len(r['ks'])))}, the subject saw {seen}: lost "
                  f"{max(0, seen - len(r['ks']))}", flush=True)
    for viewer in (False, True):
        print(f"\n# SIGTERM mid-run, 3D view {'on (a viser client connected)' if viewer else 'off'}")
        for i in range(n):
            r = _tmp(sigterm_case, viewer=viewer)
            print(f"{i + 1}  exit {r['rc']} in {r['sigterm_s'] * 1000:.0f} ms; run "
                  f"{r['run']['status']}, {r['in_db']} samples in the database, the subject "
                  f"saw {r['k_seen']}: lost {r['lost']}, contiguous {r['contiguous']}",
                  flush=True)
    print("\n# SIGTERM mid-run while another program holds the database's write lock")
    for i in range(n):
        r = _tmp(sigterm_locked_case)
        print(f"{i + 1}  exit {r['rc']} in {r['sigterm_s'] * 1000:.0f} ms; {r['in_db']} samples in "
              f"the database, {r['in_unsaved']} in the .unsaved file, the subject saw "
              f"{r['k_seen']}: lost {r['lost']}; run left {r['status']}", flush=True)


if __name__ == "__main__":
    main()
