"""What each LISC design keeps of FISC's advantage (issue 21 §1, §5): every design the issue
names, measured the way a pilot measures it (``run_pilot``: the protocol's allocation, the
virtual subjects, the 25 Hz loop), 16 subjects, cohort seeds 0, 1, 2, both cohorts.

Share kept = (RMSE_NC − RMSE_LISC) / (RMSE_NC − RMSE_FISC), from the cohort means. Targets
for the task design (the default): ≥ 28 % on every seed of the LQ cohort, ≥ 10 % mean on the
calibrated cohort. NC and FISC are the designed ones in every row; the published row runs the
paper's K_LI and Ξ (lagged integrator) against them.

Run: .venv/bin/python bench/lisc_task.py [--seeds 0 1 2] [--subjects 16]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from threadpoolctl import threadpool_limits

from controllers import PUBLISHED, design_lisc, run_design, system_matrices
from controllers.lisc import LISCTarget
from controllers.lisc_task import design_lisc_task


def designs():
    d = run_design()
    base = d.controllers
    sys_ = system_matrices(d.params)
    out = {}
    out["mismatch, ρ = 1e-4 (lagged)"] = (base, f"mismatch {d.lisc.mismatch:.3f}")
    m8 = design_lisc(sys_, LISCTarget.of(d.fisc, d.coop), rho=1e-8)
    out["mismatch, ρ = 1e-8 (lagged)"] = (dataclasses.replace(base, K_LI=m8.K_LI),
                                          f"mismatch {m8.mismatch:.3f}")
    out["published K_LI and Ξ (lagged), designed FISC"] = (dataclasses.replace(
        base, K_LI=np.array(PUBLISHED.K_LI), Xi_a=np.array(PUBLISHED.Xi_a),
        Xi_h=np.array(PUBLISHED.Xi_h)), "–")
    for upd in ("lagged", "lag-free"):
        t0 = time.perf_counter()
        t = design_lisc_task(d.params, base, update=upd)
        el = time.perf_counter() - t0
        out[f"task ({upd})" + (" — the default" if upd == "lag-free" else "")] = (
            dataclasses.replace(base, K_LI=t.K_LI, lisc_update=upd),
            f"design cohort {t.share_design:.0%}, k_s {t.k_s:.0f}/s, radius "
            f"{t.radius_design_human:.4f}/{t.radius_best_response:.4f}, {el:.0f} s")
    return d.params, out


def one(job):
    name, cs, params, cohort, seed, n = job
    from study.simulation.pilot import run_pilot
    with threadpool_limits(limits=1, user_api="blas"):
        tab = run_pilot(n, cs, params, seed=seed, cohort=cohort).table()
    return name, cohort, seed, {c: tab[c]["rmse_mean"] for c in ("NC", "FISC", "LISC")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--subjects", type=int, default=16)
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()};"
          f" {a.subjects} virtual subjects, cohort seeds {a.seeds}")
    with threadpool_limits(limits=1, user_api="blas"):
        params, sets = designs()
    jobs = [(name, cs, params, coh, s, a.subjects) for name, (cs, _) in sets.items()
            for coh in ("lq", "calibrated") for s in a.seeds]
    res = {}
    with ProcessPoolExecutor(2) as ex:
        for name, coh, seed, t in ex.map(one, jobs):
            res.setdefault((name, coh), []).append(t)
    print("| LISC | design figures | LQ cohort: LISC RMSE (m), share kept per seed | "
          "calibrated cohort: LISC RMSE (m), share kept per seed (mean) |")
    print("|---|---|---|---|")
    for name, (cs, note) in sets.items():
        cells = []
        for coh in ("lq", "calibrated"):
            ts = res[(name, coh)]
            sh = [(t["NC"] - t["LISC"]) / (t["NC"] - t["FISC"]) for t in ts]
            li = np.mean([t["LISC"] for t in ts])
            cells.append(f"{li:.3f}; " + ", ".join(f"{x:.1%}" for x in sh)
                         + (f" (mean {np.mean(sh):.1%})" if coh == "calibrated" else ""))
        print(f"| {name} | {note} | {cells[0]} | {cells[1]} |", flush=True)
    for coh in ("lq", "calibrated"):
        ts = res[(next(iter(sets)), coh)]
        print(f"# {coh}: NC {np.mean([t['NC'] for t in ts]):.3f} m, FISC "
              f"{np.mean([t['FISC'] for t in ts]):.3f} m (designed, means over seeds)")


if __name__ == "__main__":
    t0 = time.time()
    main()
    print(f"{time.time() - t0:.0f} s")
