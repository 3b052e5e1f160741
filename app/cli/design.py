"""``lisc design``, ``lisc paper``, ``lisc npdg-noise``: the controller design and the
paper's numbers beside ours."""
from __future__ import annotations

import json
import sys
import time

from .common import CLIError, at_least, load_json, positive_float, write_text

__all__ = ["register", "load_params", "BLAS_THREADS", "blas_setting"]

#: BLAS threads for every command (see :func:`app.cli.main`).
BLAS_THREADS = 1


def blas_setting() -> list:
    """The BLAS libraries loaded and their thread counts now (for the design JSON)."""
    from threadpoolctl import threadpool_info
    return [{k: i.get(k) for k in ("internal_api", "version", "num_threads", "prefix")}
            for i in threadpool_info() if i.get("user_api") == "blas"]


def load_params(spec: str, v: float | None):
    """``--params`` ("paper" or a JSON file of VMParams, bare or in a design file's
    ``params`` block), with ``--v`` over it."""
    from controllers import PAPER_PARAMS, VMParams
    if spec == "paper":
        params = PAPER_PARAMS
    else:
        data = load_json(spec, "--params")
        try:
            params = VMParams.from_dict(data.get("params", data) if isinstance(data, dict) else data)
        except ValueError as exc:
            raise CLIError(f"--params: {exc}") from None
    if v is not None:
        try:
            params = VMParams(**{**params.to_dict(), "v": v})
        except ValueError as exc:
            raise CLIError(f"--v: {exc}") from None
    return params


def _fmt(a, nd=3) -> str:
    import numpy as np
    return np.array2string(np.asarray(a, dtype=float), precision=nd, suppress_small=True,
                           separator=", ", max_line_width=200).replace("\n", "")


def cmd_design(args) -> int:
    from controllers import DesignError, run_design
    from controllers.lisc_task import DesignCohort
    from app.versions import library_versions
    params = load_params(args.params, args.v)
    try:
        cohort = DesignCohort(size=args.cohort_size, seed=args.cohort_seed,
                              duration_s=args.cohort_run_s)
    except ValueError as exc:
        raise CLIError(f"--cohort-*: {exc}") from None
    t0 = time.perf_counter()
    try:
        design = run_design(params, xi_method=args.xi, lisc_rho=args.rho,
                            lisc_objective=args.objective, lisc_cohort=cohort,
                            lisc_update=args.update,
                            progress=lambda s: print(f"[design] {s} …", file=sys.stderr))
    except DesignError as exc:
        raise CLIError(f"design failed: {exc}") from None
    total = time.perf_counter() - t0
    d = design.to_dict()
    d["library_versions"] = library_versions()
    d["blas"] = {"libraries": blas_setting(), "threads_limit": BLAS_THREADS}
    d["timings_s"]["total"] = total
    out = write_text(args.out, json.dumps(d, indent=2), "--out")
    f, n, li = design.fisc, design.npdg, design.lisc
    rows = [
        ("params", f"v={params.v} L={params.L} α_e={params.alpha_e} a_e={params.a_e}", ""),
        ("NC", f"K_NC = {_fmt(design.K_NC)}", f"{d['timings_s']['nc']:.3f} s"),
        ("1 FISC", f"K_FI = {_fmt(f.K_a)}  J_g {f.J_g0:.4f} → {f.J_g:.4f}  "
                   f"({f.iterations} SQP it, {f.nash_solves} Nash solves, "
                   f"{f.equilibrium_jumps} jumps)", f"{d['timings_s']['fisc']:.3f} s"),
        ("2 NPDG", f"β = {n.beta:.3f}  Δ = {n.delta:g}  gain error {n.gain_error:.1e}  "
                   f"(f) {'ok' if n.constraint_f_ok else 'VIOLATED'}",
         f"{d['timings_s']['npdg']:.3f} s"),
        ("3 coop. state", f"Ξ ({design.coop.method}): Ξ_a = {_fmt(design.coop.Xi_a.ravel())}"
                          f"  Ξ_h = {_fmt(design.coop.Xi_h)}", f"{d['timings_s']['cooperation']:.3f} s"),
        ("", "reconstruction error of [d_m, dα] along the FISC loop (rel. RMS; Ξ = 0: 1): "
             + ", ".join(f"{m} {e:.3f}" for m, e in design.xi_errors.items()), ""),
        ("4 LISC", f"K_LI = {_fmt(li.K_LI, 2)}  mismatch {li.mismatch:.3f} at 25 Hz "
                   f"({li.mismatch_continuous:.3f} continuous), rel.; ρ = {li.rho:g}, "
                   f"{li.iterations} BFGS it, converged"
                   + ("" if design.lisc_task is None else " (reported; the task design runs)"),
         f"{d['timings_s']['lisc']:.3f} s"),
    ]
    t = design.lisc_task
    if t is not None:
        rows.append(("4 LISC (task)",
                     f"K_LI = {_fmt(t.K_LI, 2)}  ({t.update} integrator, k_s {t.k_s:.1f}/s)  "
                     f"design cohort ({t.cohort.size} LQ humans, seed {t.cohort.seed}): d_m RMSE "
                     f"NC {t.rmse_dm['NC']:.4f} FISC {t.rmse_dm['FISC']:.4f} LISC "
                     f"{t.rmse_dm['LISC']:.4f} m, share kept {t.share_design:.0%}, d_v "
                     f"{t.dv_ratio:.2f} × FISC's, radius {t.radius_design_human:.4f} (design "
                     f"human) / {t.radius_best_response:.4f} (best response); {t.iterations} "
                     f"SLSQP it, converged", f"{d['timings_s']['lisc_task']:.3f} s"))
    w = max(len(r[0]) for r in rows)
    for name, val, tm in rows:
        print(f"{name:<{w}}  {val}  {tm}")
    print(f"total {total:.2f} s; wrote {out}")
    return 0


def cmd_paper(args) -> int:
    from controllers.reproduction import reproduction_rows
    params = load_params(args.params, None)
    rows = reproduction_rows(params, noise_seeds=args.seeds)
    if args.json:
        print(json.dumps([r.to_dict() for r in rows], indent=2, default=str))
        return 0
    print(f"{'name':<20} {'status':<17} {'max|diff|':>10}  note")
    for r in rows:
        diff = "" if r.max_abs_diff is None else f"{r.max_abs_diff:.4f}"
        print(f"{r.name:<20} {r.status:<17} {diff:>10}  {r.note}")
        if not args.brief:
            print(f"{'':<20}   published: {json.dumps(r.published, default=str)}")
            print(f"{'':<20}   ours:      {json.dumps(r.ours, default=str)}")
    return 0


def cmd_npdg_noise(args) -> int:
    import numpy as np
    from controllers import NoiseStudyConfig, PUBLISHED, noise_study, run_design, system_matrices
    params = load_params(args.params, None)
    design = run_design(params, progress=lambda s: print(f"[design] {s} …", file=sys.stderr))
    cfg = NoiseStudyConfig(seeds=args.seeds)
    t0 = time.perf_counter()
    f = design.fisc
    rows = noise_study(system_matrices(params), [f.K_a, f.K_h], [f.P_a, f.P_h],
                       [f.R_aa, design.human.R_hh], config=cfg,
                       rng=np.random.default_rng(args.seed))
    el = time.perf_counter() - t0
    print(f"x0 per run: {list(cfg.x0s)}; horizon {cfg.horizon} s at dt {cfg.dt} s; "
          f"SNR = 10·log10(mean(s²)/σ²) per channel of x and u; {cfg.seeds} seeds "
          f"(seed {args.seed}); Δ grid step {cfg.delta_step}")
    pub = {r[0]: r[1:] for r in PUBLISHED.noise_table}
    print(f"{'SNR/dB':>6} | {'max σ_d':>17} | {'max‖x_p−x‖':>17} | {'Δ':>13} | paper (σ, ‖Δx‖, Δ)")
    for r in rows:
        p = pub.get(int(r.snr_db), ("", "", ""))
        print(f"{r.snr_db:6.0f} | {r.max_sigma_mean:8.4f} ± {r.max_sigma_sd:6.4f} | "
              f"{r.max_dx_mean:8.4f} ± {r.max_dx_sd:6.4f} | {r.delta_mean:5.3f} ± {r.delta_sd:5.3f} "
              f"| {p}" + (f"  ({r.n_failed} infeasible)" if r.n_failed else ""))
    print(f"{el:.1f} s")
    return 0


def register(sub) -> None:
    from controllers import XI_METHODS
    d = sub.add_parser("design", help="run NC and design steps 1–4, write a design JSON")
    d.add_argument("--params", default="paper", help="'paper' or a JSON file of VMParams")
    d.add_argument("--v", type=float, default=None, help="override the velocity (m/s)")
    d.add_argument("--out", default="design.json")
    d.add_argument("--xi", choices=XI_METHODS, default="paper",
                   help="how the cooperation state's Ξ is formed (default: paper, which "
                        "reproduces the printed Ξ; see docs/paper-errata.md erratum 10)")
    d.add_argument("--rho", type=positive_float, default=1e-4,
                   help="the mismatch objective's gain regulariser ρ in mismatch² + ρ‖K_LI‖² "
                        "(default 1e-4; docs/lisc-xi.md)")
    d.add_argument("--objective", choices=("task", "mismatch"), default="task",
                   help="how LISC's gains are chosen: task (default, for studies: d_m RMSE "
                        "on the study's courses over a design cohort of LQ humans, d_v no "
                        "worse than FISC's) or mismatch (u_a of FISC, eq. optim_varga_k: to "
                        "reproduce the paper); docs/lisc-xi.md")
    d.add_argument("--update", choices=("lag-free", "lagged"), default="lag-free",
                   help="the task design's sampled integrator, which the runtime then runs "
                        "(default lag-free; the mismatch design is always lagged)")
    d.add_argument("--cohort-size", type=at_least(1), default=4,
                   help="LQ humans in the task design's cohort (default 4)")
    d.add_argument("--cohort-seed", type=int, default=2026,
                   help="the design cohort's seed (default 2026; the pilot's are 0, 1, 2)")
    d.add_argument("--cohort-run-s", type=positive_float, default=100.0,
                   help="length of each design run (s; default 100, the study's run_s)")
    d.set_defaults(fn=cmd_design)

    r = sub.add_parser("paper", help="every printed number of the paper beside ours")
    r.add_argument("--json", action="store_true")
    r.add_argument("--brief", action="store_true", help="omit the matrices")
    r.add_argument("--params", default="paper")
    r.add_argument("--seeds", type=at_least(2), default=20, help="seeds for the noise table")
    r.set_defaults(fn=cmd_paper)

    n = sub.add_parser("npdg-noise", help="Table res_traj_noise: NPDG identification with noise")
    n.add_argument("--seeds", type=at_least(2), default=20,
                   help="seeds per noise level (a standard deviation needs two)")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--params", default="paper")
    n.set_defaults(fn=cmd_npdg_noise)
