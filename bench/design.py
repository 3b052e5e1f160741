"""Benchmark of the design pipeline (issues 2 and 13). Prints median times and counts; not a
timed test.

Run: .venv/bin/python bench/design.py
Targets on a 2-core machine: one Nash solve < 5 ms, whole pipeline < 5 s, `lisc design`
beside two busy processes ≤ 2 × idle. Also: the seeded hard game set (solved, wrong roots).
"""
from __future__ import annotations

import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers import (PUBLISHED, LISCTarget, design_fisc, design_lisc, identify_npdg,
                         run_design, system_matrices, vm_game_nash)
from controllers.pipeline import IDENT_X0S
from controllers.npdg import closed_loop_trajectory
from controllers.game import split_R_a


def median_time(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    from threadpoolctl import threadpool_limits
    # As `lisc` runs them (app/cli/__init__.py): one BLAS thread for these small matrices.
    with threadpool_limits(limits=1, user_api="blas"):
        timings()
    loaded()
    hard()


def timings():
    m = system_matrices()
    Qa = np.array(PUBLISHED.Q_a_FI)
    nash = vm_game_nash(m, Qa, *split_R_a(PUBLISHED.R_a_FI))
    cold = median_time(lambda: vm_game_nash(m, Qa, *split_R_a(PUBLISHED.R_a_FI)), 200)
    warm = median_time(lambda: vm_game_nash(m, Qa * 1.01, *split_R_a(PUBLISHED.R_a_FI),
                                            K0=nash.K), 200)
    fisc = design_fisc(m)
    t_fisc = median_time(lambda: design_fisc(m), 5)
    K = np.vstack([fisc.K_a, fisc.K_h])
    t = np.arange(0, 10.0001, 0.04)
    X = np.vstack([closed_loop_trajectory(m.A - m.B @ K, x0, t) for x0 in IDENT_X0S])
    xm = float(np.linalg.norm(X, axis=1).max())
    t_lmi = median_time(lambda: identify_npdg(m.A, [m.B_a, m.B_h], K, [fisc.P_a, fisc.P_h],
                                              [np.eye(1), np.diag([1.05, 0.9])], x_max=xm,
                                              delta_grid=[0.15]), 10)
    d = run_design()
    target = LISCTarget.of(d.fisc, d.coop)
    t_lisc = median_time(lambda: design_lisc(m, target), 3)
    t_all = median_time(run_design, 3)
    t_cli = median_time(_cli_design, 3)
    from controllers.lisc_task import design_lisc_task
    t0 = time.perf_counter()
    task = design_lisc_task(d.params, d.controllers)
    t_task = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app.cli", "design", "--out",
                    "/tmp/lisc-bench-design.json"], check=True, capture_output=True)
    t_cli_task = time.perf_counter() - t0
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()}, {__import__('os').cpu_count()} cores")
    print(f"Nash solve, cold (team-LQR start)   {cold * 1e3:8.2f} ms   target < 5 ms")
    print(f"Nash solve, warm (K0, as in the SQP) {warm * 1e3:8.2f} ms   target < 5 ms")
    print(f"FISC bilevel SQP                    {t_fisc:8.3f} s    ({fisc.nash_solves} Nash solves)")
    print(f"NPDG LMI (one Δ, Clarabel)          {t_lmi * 1e3:8.1f} ms")
    print(f"LISC design (nested optimisation)   {t_lisc:8.3f} s")
    print(f"whole pipeline run_design()         {t_all:8.3f} s    target < 5 s")
    print(f"whole `lisc design --objective mismatch` (new process) {t_cli:8.3f} s (imports incl.)")
    print(f"LISC task design (SLSQP, {task.iterations} it, {task.evaluations} candidate runs) "
          f"{t_task:8.3f} s    target ≤ 60 s")
    print(f"whole `lisc design` (task, the default; new process) {t_cli_task:8.3f} s")


def _cli_design():
    # the mismatch objective: the figures before issue 21 are of this one
    subprocess.run([sys.executable, "-m", "app.cli", "design", "--objective", "mismatch",
                    "--out", "/tmp/lisc-bench-design.json"], check=True, capture_output=True)


def loaded():
    """`lisc design` (one BLAS thread) idle and beside two busy processes; the library with
    the BLAS default threads beside them, for contrast."""
    from threadpoolctl import threadpool_info, threadpool_limits
    idle = median_time(_cli_design, 3)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        time.sleep(1.0)
        under = median_time(_cli_design, 3)
        n_default = max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
        with threadpool_limits(limits=n_default, user_api="blas"):
            lib_default = median_time(run_design, 3)
        with threadpool_limits(limits=1, user_api="blas"):
            lib_one = median_time(run_design, 3)
    finally:
        for p in busy:
            p.kill()
    print(f"`lisc design`, idle                  {idle:8.3f} s")
    print(f"`lisc design`, 2 busy processes      {under:8.3f} s    = {under / idle:.2f} × idle "
          f"(target ≤ 2)")
    print(f"run_design(), 2 busy, {n_default} BLAS threads  {lib_default:8.3f} s    "
          f"(1 thread: {lib_one:.3f} s)")


def hard():
    """The seeded hard set of tests/controllers/hard_games.py, cold start."""
    from controllers import DesignError, feedback_nash
    from tests.controllers.hard_games import hard_games, is_stabilising_nash
    games = hard_games()
    counts = {"team-LQR start": 0, "fallbacks": 0, "failed": 0, "wrong": 0}
    t0 = time.perf_counter()
    for A, B, Q, R in games:
        try:
            r = feedback_nash(A, B, Q, R)
        except DesignError:
            counts["failed"] += 1
            continue
        counts["team-LQR start" if r.start == "lqr" else "fallbacks"] += 1
        if not is_stabilising_nash(A, B, Q, R, r.P, r.K):
            counts["wrong"] += 1
    el = time.perf_counter() - t0
    print(f"hard set ({len(games)} games, cold start): solved "
          f"{counts['team-LQR start'] + counts['fallbacks']} ({counts['team-LQR start']} from the "
          f"team-LQR start, {counts['fallbacks']} by the fallbacks), failed {counts['failed']}, "
          f"wrong roots {counts['wrong']}; {el:.1f} s")


if __name__ == "__main__":
    main()
