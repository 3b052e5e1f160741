"""Crash benchmark (issue 6): kill -9 of `lisc serve` mid-run at random moments, then a
restart on the same database. Prints figures; the same cycle is a pytest test
(tests/app/test_faults.py) with two fixed moments.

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

from tests.app.faults import kill_cycle  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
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


if __name__ == "__main__":
    main()
