"""Subcommands for simulation and studies (registered by :mod:`app.cli`)."""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

__all__ = ["register"]


def _cli_error(msg):
    from app.errors import CLIError
    return CLIError(msg)


def _controllers(args):
    from study.designs import DesignFileError, load_controller_set
    try:
        return load_controller_set(args.design)
    except DesignFileError as exc:
        raise _cli_error(f"--design: {exc}") from None


def _write_samples_csv(path: Path, samples, extra: dict | None = None) -> None:
    from controllers.loop import COLUMNS
    extra = extra or {}
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*extra.keys(), *COLUMNS])
        pre = list(extra.values())
        for row in samples:
            w.writerow([*pre, *(f"{v:.9g}" for v in row)])


def cmd_simulate(args) -> int:
    from controllers.references import TrackConfig, make_track
    from study.pilot import simulate_run
    from study.virtual_subject import SubjectTraits, draw_cohort
    import numpy as np
    cs, params = _controllers(args)
    if args.duration <= 0:
        raise _cli_error("--duration: expected a positive number of seconds")
    traits = draw_cohort(1, np.random.default_rng(args.seed))[0]
    track = make_track(TrackConfig(kind=args.trajectory, duration=args.duration, v=params.v))
    loop = simulate_run(args.condition, args.trajectory, cs, params, traits, track=track)
    print(f"{args.condition} on the {args.trajectory} track ({cs.source} controllers, "
          f"v = {params.v} m/s, {track.n_ticks} ticks): RMSE d_m = {loop.rmse():.4f} m")
    try:
        if args.out:
            _write_samples_csv(Path(args.out), loop.samples)
            print(f"wrote {args.out}")
        if args.plot:
            from app.plots import plot_run
            plot_run(track, loop.samples, args.plot,
                     title=f"{args.condition}, {args.trajectory} track, RMSE {loop.rmse():.3f} m")
            print(f"wrote {args.plot}")
    except OSError as exc:
        raise _cli_error(f"cannot write output: {exc}") from None
    return 0


def cmd_pilot(args) -> int:
    from controllers import PUBLISHED
    from study.pilot import run_pilot
    cs, params = _controllers(args)
    if args.subjects < 1:
        raise _cli_error("--subjects: expected at least 1")

    def bar(done, total):
        if args.json:
            return
        w = 30
        f = int(w * done / total)
        print(f"\r[{'#' * f}{'.' * (w - f)}] {done}/{total} runs", end="", file=sys.stderr,
              flush=True)

    res = run_pilot(args.subjects, cs, params, seed=args.seed, duration=args.duration,
                    progress=bar)
    if not args.json:
        print(file=sys.stderr)
    table = res.table()
    if args.out:
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
            with (out / "runs.csv").open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["subject", "position", "condition", "label", "trajectory", "rmse"])
                for r in res.runs:
                    w.writerow([r.subject, r.position, r.condition, r.label, r.trajectory,
                                f"{r.rmse:.6f}"])
            for r in res.runs:
                _write_samples_csv(out / f"samples_s{r.subject:03d}_{r.position}.csv", r.samples,
                                   {"subject": r.subject, "condition": r.condition,
                                    "trajectory": r.trajectory})
        except OSError as exc:
            raise _cli_error(f"--out: cannot write {out}: {exc}") from None
    if args.json:
        print(json.dumps({"n_subjects": res.n_subjects, "conditions": table,
                          "elapsed_s": res.elapsed_s}))
        return 0
    paper = dict(zip(("NC", "FISC", "LISC"), PUBLISHED.rmse))
    print(f"RMSE of d_m per condition, mean (SD) over {res.n_subjects} virtual subjects "
          f"({cs.source} controllers, v = {params.v} m/s); paper: n = 16 people")
    print(f"{'':6} {'ours':>18} {'paper':>18}")
    for c in ("NC", "FISC", "LISC"):
        t = table[c]
        pm, ps = paper[c]
        print(f"{c:6} {t['rmse_mean']:9.3f} ({t['rmse_sd']:.3f}) {pm:9.3f} ({ps:.3f})")
    print(f"{res.elapsed_s:.1f} s" + (f"; wrote {args.out}" if args.out else ""))
    return 0


def register(sub) -> None:
    s = sub.add_parser("simulate", help="one headless run with a virtual subject")
    s.add_argument("--condition", required=True, choices=["NC", "FISC", "LISC"])
    s.add_argument("--trajectory", required=True, choices=["step", "v"])
    s.add_argument("--design", default=None, help="design JSON (default: the published set)")
    s.add_argument("--seed", type=int, default=0, help="the virtual subject's seed")
    s.add_argument("--duration", type=float, default=100.0, help="run length in s")
    s.add_argument("--out", default=None, help="write the samples as CSV")
    s.add_argument("--plot", default=None, help="write a PNG like the paper's figures")
    s.set_defaults(fn=cmd_simulate)

    p = sub.add_parser("pilot", help="a whole study with virtual subjects")
    p.add_argument("--subjects", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--design", default=None, help="design JSON (default: the published set)")
    p.add_argument("--duration", type=float, default=100.0, help="run length in s")
    p.add_argument("--out", default=None, help="write runs.csv and the samples into DIR")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_pilot)
