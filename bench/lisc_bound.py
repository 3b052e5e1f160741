"""Why LISC keeps what it keeps (issue 21 §3): the human's reaction delay bounds it.

LISC learns about the manipulator's error d_m only through the human's input u_h, so it can
act on a change of the red line no earlier than the human reacts to it. The bound: FISC's own
gain K_FI acting on a d_m that misses the last D ticks of reference change,
``u_a = −K_FI·(x + e₁·(r_m[k] − r_m[k−D]))`` with D each subject's reaction delay (it needs
the full state, so it is a yardstick, not a controller one could run). Beside it, at the
subjects' delays scaled by 0 (prompt reactions), ½ and 1 (the LQ cohort as drawn):

* the task-designed LISC (``lisc design``'s default; designed on the delayed cohort),
* the policy-inversion LISC (static, lag-free: x̂_m read back from u_h = −K_h x of the FI
  game's Nash human, then u_a = −K_FI x̂; ``controllers.lisc_task.policy_inversion``).

Share kept = (RMSE_NC − RMSE_X)/(RMSE_NC − RMSE_FISC) from the cohort means. The cohorts are
the pilot's LQ cohorts (16 humans of seeds 0, 1, 2, drawn as ``lisc pilot --cohort lq``
draws them), each driving the study's step and V courses once with the study's input map
(deadzone 0.1), run as one vectorised loop (``controllers.lq_human.LQCohort``, the same
human as the pilot's virtual subject tick for tick; its noise streams are those of run
index 1, 2 rather than the pilot's allocation order).

Run: .venv/bin/python bench/lisc_bound.py [--design design.json] [--seeds 0 1 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from threadpoolctl import threadpool_limits

from controllers import run_design
from controllers.lisc_task import policy_inversion, static_to_K_LI
from controllers.lq_human import LQCohort, draw_lq_humans
from controllers.references import TRAJECTORY_TYPES, TrackConfig, make_track

SCALES = (0.0, 0.5, 1.0)


def controller_sets(design_path: str | None):
    if design_path:
        from study.protocol.designs import load_controller_set
        cs, params = load_controller_set(design_path)
    else:
        d = run_design(lisc_objective="task")
        cs, params = d.controllers, d.params
    g_v, g_h = policy_inversion(cs.K_FI, cs.K_h)
    inv = dataclasses.replace(cs, K_LI=static_to_K_LI(500.0, g_v, g_h, cs.Xi_a, cs.Xi_h),
                              lisc_update="lag-free")
    return cs, inv, params


def shares(cs, inv, params, seed: int, scale: float, n: int) -> dict:
    humans = [dataclasses.replace(h, delay_s=h.delay_s * scale)
              for h in draw_lq_humans(n, np.random.default_rng(seed))]
    tracks = [make_track(TrackConfig(kind=k, v=params.v)) for k in TRAJECTORY_TYPES]
    lq = LQCohort(params, humans, tracks)
    r = {c: float(lq.run(c, [cs]).rmse().mean()) for c in ("NC", "FISC")}
    r["LISC (task design)"] = float(lq.run("LISC", [cs]).rmse().mean())
    r["LISC (policy inversion)"] = float(lq.run("LISC", [inv]).rmse().mean())
    off = -float(np.asarray(cs.K_FI).reshape(4)[0]) * lq.reference_lag()
    r["bound (K_FI, d_m D ticks late)"] = float(lq.run("FISC", [cs], u_a_offset=off).rmse().mean())
    gap = r["NC"] - r["FISC"]
    return {k: (v, (r["NC"] - v) / gap) for k, v in r.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--design", default=None, help="a design JSON (default: design now, task)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--subjects", type=int, default=16)
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()};"
          f" LQ cohorts of {a.subjects}, seeds {a.seeds}")
    cs, inv, params = controller_sets(a.design)
    print(f"# LISC task design K_LI = {np.round(cs.K_LI, 2).tolist()} ({cs.lisc_update})")
    rows = {}
    for scale in SCALES:
        for seed in a.seeds:
            for k, v in shares(cs, inv, params, seed, scale, a.subjects).items():
                rows.setdefault(k, {}).setdefault(scale, []).append(v)
    print("| controller | " + " | ".join(f"delay × {s:g}: RMSE (m), share kept (seeds)"
                                          for s in SCALES) + " |")
    print("|---|" + "---|" * len(SCALES))
    for k, by in rows.items():
        cells = []
        for s in SCALES:
            v = by[s]
            cells.append(f"{np.mean([x[0] for x in v]):.4f}, "
                         + ("–" if k in ("NC", "FISC") else
                            ", ".join(f"{x[1]:.0%}" for x in v)))
        print(f"| {k} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    t0 = time.time()
    with threadpool_limits(limits=1, user_api="blas"):
        main()
    print(f"{time.time() - t0:.0f} s")
