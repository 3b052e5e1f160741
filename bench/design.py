"""Benchmark of the design pipeline (issue 2). Prints median times; not a timed test.

Run: .venv/bin/python bench/design.py
Targets on a 2-core machine: one Nash solve < 5 ms, whole pipeline < 5 s.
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

from controllers import (PUBLISHED, design_fisc, design_lisc, identify_npdg,  # noqa: E402
                         run_design, system_matrices, vm_game_nash)
from controllers.pipeline import IDENT_X0S  # noqa: E402
from controllers.npdg import closed_loop_trajectory  # noqa: E402


def median_time(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    m = system_matrices()
    Qa = np.array(PUBLISHED.Q_a_FI)
    nash = vm_game_nash(m, Qa, np.eye(1), np.zeros((2, 2)))
    cold = median_time(lambda: vm_game_nash(m, Qa, np.eye(1), np.zeros((2, 2))), 200)
    warm = median_time(lambda: vm_game_nash(m, Qa * 1.01, np.eye(1), np.zeros((2, 2)),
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
    c = d.controllers
    t_lisc = median_time(lambda: design_lisc(m, c.K_FI, c.K_h, c.Xi_a, c.Xi_h), 3)
    t_all = median_time(run_design, 3)
    t_cli = median_time(lambda: subprocess.run([sys.executable, "-m", "app.cli", "design",
                                                "--out", "/tmp/lisc-bench-design.json"],
                                               check=True, capture_output=True), 3)
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()}, {__import__('os').cpu_count()} cores")
    print(f"Nash solve, cold (team-LQR start)   {cold * 1e3:8.2f} ms   target < 5 ms")
    print(f"Nash solve, warm (K0, as in the SQP) {warm * 1e3:8.2f} ms   target < 5 ms")
    print(f"FISC bilevel SQP                    {t_fisc:8.3f} s    ({fisc.nash_solves} Nash solves)")
    print(f"NPDG LMI (one Δ, Clarabel)          {t_lmi * 1e3:8.1f} ms")
    print(f"LISC design (nested optimisation)   {t_lisc:8.3f} s")
    print(f"whole pipeline run_design()         {t_all:8.3f} s    target < 5 s")
    print(f"whole `lisc design` (new process)   {t_cli:8.3f} s    (includes imports)")


if __name__ == "__main__":
    main()
