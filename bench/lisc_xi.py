"""In silico (issue 13 §2): how much of FISC's advantage over NC does LISC keep with each way
of forming the cooperation state's Ξ? The same virtual cohort (`lisc pilot`'s, one seed) runs
NC, FISC and LISC with a design for each method, and with the published gains.

Share kept = (RMSE_NC − RMSE_LISC) / (RMSE_NC − RMSE_FISC), from the per-subject means.
Virtual subjects are not people (docs/benchmarks.md, issue 15): the figures compare the Ξ
methods with each other, not with the paper's study.

Run: .venv/bin/python bench/lisc_xi.py [--subjects 16] [--seeds 0 1 2]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from threadpoolctl import threadpool_limits

from controllers import XI_METHODS, published_controller_set, run_design
from study.simulation.pilot import run_pilot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=16)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()};"
          f" {a.subjects} virtual subjects, cohort seeds {a.seeds}")
    sets = {}
    for m in XI_METHODS:
        d = run_design(xi_method=m)
        sets[f"designed, Ξ {m}"] = (d.controllers, d.params, d.lisc.mismatch,
                                    d.xi_errors[m])
    pub = published_controller_set()
    sets["published gains"] = (pub, run_design().params, None, None)
    print("| controller set | Ξ error | u_a mismatch (25 Hz) | NC RMSE | FISC RMSE | LISC RMSE"
          " | share of FISC's advantage kept |")
    print("|---|---|---|---|---|---|---|")
    for name, (cs, params, mis, err) in sets.items():
        shares, t = [], {c: [] for c in ("NC", "FISC", "LISC")}
        for seed in a.seeds:
            tab = run_pilot(a.subjects, cs, params, seed=seed).table()
            for c in t:
                t[c].append(tab[c]["rmse_mean"])
            nc, fi, li = (tab[c]["rmse_mean"] for c in ("NC", "FISC", "LISC"))
            shares.append((nc - li) / (nc - fi))
        f = {c: f"{np.mean(v):.4f}" for c, v in t.items()}
        print(f"| {name} | {'–' if err is None else f'{err:.3f}'} | "
              f"{'–' if mis is None else f'{mis:.3f}'} | {f['NC']} | {f['FISC']} | {f['LISC']} |"
              f" {np.mean(shares):.0%} (seeds: {', '.join(f'{s:.0%}' for s in shares)}) |",
              flush=True)


if __name__ == "__main__":
    t0 = time.time()
    with threadpool_limits(limits=1, user_api="blas"):
        main()
    print(f"{time.time() - t0:.0f} s")
