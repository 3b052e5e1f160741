"""Fit the virtual cohort on the paper's NC and FISC conditions (issues 15, 21). Prints figures.

Run: .venv/bin/python bench/calibrate_cohort.py [--grid] [--fit-blind] [--design FILE]
Targets, for 16-subject cohorts over seeds 0, 1, 2: NC mean RMSE within ±20 % of 0.502 m
and between-subject SD within ±30 % of 0.264 m (``threshold_m``, ``skill_sigma``; ``--grid``
searches them); FISC mean within ±25 % of 0.327 m, SD within ±35 % of 0.216 m
(``blind_share``, the one trait added for it; ``--fit-blind`` searches it on NC and FISC
runs only). The fits use the published controller set, the one the paper's people drove.
LISC is never simulated during a fit: its figures below are a prediction (target: mean
within ±25 % of 0.349 m). ``--design`` adds the same table for a designed set. The NC effort
reference of the questionnaire model is measured here too.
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

from controllers import PUBLISHED, published_controller_set
from controllers.model import PAPER_PARAMS
from controllers.references import TrackConfig, make_track
from study.simulation.pilot import QUESTIONNAIRE, run_effort, simulate_run
from study.simulation.virtual_subject import COHORT, draw_cohort

CS = published_controller_set(PAPER_PARAMS)
TRACKS = {k: make_track(TrackConfig(kind=k, duration=100.0, v=PAPER_PARAMS.v))
          for k in ("step", "v")}


def cohort_stats(model, seed: int, conditions=("NC",), n: int = 16, cs=CS) -> dict:
    """Per condition: the subjects' RMSE (mean of their two runs) and effort."""
    rng = np.random.default_rng(seed)
    traits = draw_cohort(n, rng, model)
    out = {}
    for c in conditions:
        rm, ef = [], []
        for t in traits:
            loops = [simulate_run(c, k, cs, PAPER_PARAMS, t, track=TRACKS[k], run_index=i + 1)
                     for i, k in enumerate(("step", "v"))]
            rm.append(np.mean([lp.rmse() for lp in loops]))
            ef.append(np.mean([run_effort(lp.samples) for lp in loops]))
        out[c] = (np.array(rm), np.array(ef))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", action="store_true", help="search threshold_m × skill_sigma")
    ap.add_argument("--fit-blind", action="store_true",
                    help="search blind_share on FISC (NC and FISC runs only)")
    ap.add_argument("--design", default=None, help="also report a designed set (design JSON)")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}")
    seeds = (0, 1, 2)
    if args.grid:
        print("threshold_m skill_sigma: NC mean (SD) per seed")
        for th in (0.55, 0.6, 0.65, 0.7):
            for sg in (0.55, 0.62, 0.7):
                m = dataclasses.replace(COHORT, threshold_m=th, skill_sigma=sg)
                st = [cohort_stats(m, s)["NC"][0] for s in seeds]
                print(f"  {th:.2f} {sg:.2f}: " + ", ".join(f"{x.mean():.3f} ({x.std(ddof=1):.3f})"
                                                        for x in st))
    if args.fit_blind:
        print("blind_share: FISC mean (SD) per seed (NC does not depend on it)")
        for share in (0.0, 0.25, 0.5, 0.75, 1.0):
            m = dataclasses.replace(COHORT, blind_share=share)
            st = [cohort_stats(m, s, ("FISC",))["FISC"][0] for s in seeds]
            print(f"  {share:.2f}: " + ", ".join(f"{x.mean():.3f} ({x.std(ddof=1):.3f})"
                                                 for x in st), flush=True)
    t0 = time.perf_counter()
    print(f"\nthe fitted cohort: threshold_m = {COHORT.threshold_m}, skill_sigma = "
          f"{COHORT.skill_sigma}, blind_share = {COHORT.blind_share}")
    paper = dict(zip(("NC", "FISC", "LISC"), PUBLISHED.rmse))
    sets = [("published", CS)]
    if args.design:
        from study.protocol.designs import load_controller_set
        sets.append((f"designed ({args.design})", load_controller_set(args.design)[0]))
    efforts = []
    for name, cs in sets:
        print(f"controller set: {name}")
        for s in seeds:
            st = cohort_stats(COHORT, s, ("NC", "FISC", "LISC"), cs=cs)
            efforts.append(st["NC"][1])
            cells = []
            for c in ("NC", "FISC", "LISC"):
                r = st[c][0]
                err = r.mean() / paper[c][0] - 1
                cells.append(f"{c} {r.mean():.3f} ({r.std(ddof=1):.3f}) {err:+.0%}")
            nc, fi, li = (st[c][0] for c in ("NC", "FISC", "LISC"))
            ok = abs(nc.mean() / 0.502 - 1) <= 0.2 and abs(nc.std(ddof=1) / 0.264 - 1) <= 0.3
            ok_f = abs(fi.mean() / 0.327 - 1) <= 0.25 and abs(fi.std(ddof=1) / 0.216 - 1) <= 0.35
            ok_l = abs(li.mean() / 0.349 - 1) <= 0.25
            print(f"  seed {s}: " + "; ".join(cells) + f"   NC {'met' if ok else 'MISSED'}, "
                  f"FISC {'met' if ok_f else 'MISSED'}, LISC (held out) "
                  f"{'met' if ok_l else 'MISSED'}", flush=True)
    print("  paper:  " + "; ".join(f"{c} {m:.3f} ({sd:.3f})" for c, (m, sd) in paper.items()))
    e = np.concatenate(efforts)
    print(f"NC effort (mean |ȧ| + mean |α̇|): mean {e.mean():.4f}, SD {e.std(ddof=1):.4f} "
          f"(QuestionnaireModel.effort_ref = {QUESTIONNAIRE.effort_ref})")
    # the questionnaire on NC: the simulated answers' mean and SD beside the paper's
    from study.protocol.texts import PAPER_ITEMS
    paper_q = {"Q1": PUBLISHED.q1[0], "Q2": PUBLISHED.q2[0], "Q3": PUBLISHED.q3[0]}
    for s in seeds:
        st = cohort_stats(COHORT, s)
        rng = np.random.default_rng(1000 + s)
        ans = [QUESTIONNAIRE.answers(PAPER_ITEMS, rmse=r, effort=e, leniency=rng.normal(),
                                     rng=rng) for r, e in zip(*st["NC"])]
        print(f"  seed {s} NC answers: " + "; ".join(
            f"{q} {np.mean([a[q] for a in ans]):.2f} ({np.std([a[q] for a in ans], ddof=1):.2f})"
            f" vs {paper_q[q][0]:.2f} ({paper_q[q][1]:.2f})" for q in ("Q1", "Q2", "Q3")))
    print(f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
