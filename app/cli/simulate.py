"""``lisc simulate`` and ``lisc pilot``: headless runs and whole studies with virtual
subjects (in memory, into a database, or against a running server)."""
from __future__ import annotations

import json
from pathlib import Path

from .common import CLIError, controller_set, positive_float, positive_int, progress, share

__all__ = ["register"]


def _write_samples_csv(path: Path, samples, extra: dict | None = None) -> None:
    """One run's samples (:data:`controllers.loop.COLUMNS`), ``extra`` as leading columns."""
    import pandas as pd
    from controllers.loop import COLUMNS
    df = pd.DataFrame(samples, columns=list(COLUMNS))
    for i, (name, value) in enumerate((extra or {}).items()):
        df.insert(i, name, value)
    df.to_csv(path, index=False, float_format="%.9g")


def cmd_simulate(args) -> int:
    from controllers.references import TrackConfig, make_track
    from study.simulation.pilot import simulate_run
    from study.simulation.virtual_subject import draw_cohort
    import numpy as np
    cs, params = controller_set(args)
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
            from study.outputs.plots import plot_run
            plot_run(track, loop.samples, args.plot,
                     title=f"{args.condition}, {args.trajectory} track, RMSE {loop.rmse():.3f} m")
            print(f"wrote {args.plot}")
    except OSError as exc:
        raise CLIError(f"cannot write output: {exc}") from None
    return 0


def _study_config(args):
    from study.protocol.config import StudyConfig, load_config
    from study.protocol.fields import ConfigError
    if args.study:
        try:
            return load_config(args.study), Path(args.study).read_text()
        except ConfigError as exc:
            raise CLIError(f"--study: {exc}") from None
    return StudyConfig(run_s=args.duration, controllers=args.design or "published"), None


def _print_rmse_table(table: dict, header: str) -> None:
    """Our RMSE mean (SD) per condition beside the paper's Table dev_manip_avg."""
    from controllers import PUBLISHED
    paper = dict(zip(("NC", "FISC", "LISC"), PUBLISHED.rmse))
    print(header)
    print(f"{'':6} {'ours':>18} {'paper':>18}")
    for c in ("NC", "FISC", "LISC"):
        t = table[c]
        pm, ps = paper[c]
        print(f"{c:6} {t['rmse_mean']:9.3f} ({t['rmse_sd']:.3f}) {pm:9.3f} ({ps:.3f})")


def cmd_pilot(args) -> int:
    from study.simulation.pilot import run_pilot
    if args.server:
        return _pilot_server(args)
    if args.join:
        raise CLIError("--join: goes with --server URL (the enrolment link of a running "
                       "server)")
    if args.db:
        return _pilot_db(args)
    cs, params = controller_set(args)

    bar = progress(args)

    res = run_pilot(args.subjects, cs, params, seed=args.seed, duration=args.duration,
                    progress=bar)
    bar.close()
    table = res.table()
    if args.out:
        import pandas as pd
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
            pd.DataFrame([(r.subject, r.position, r.condition, r.label, r.trajectory, r.rmse)
                          for r in res.runs],
                         columns=["subject", "position", "condition", "label", "trajectory",
                                  "rmse"]).to_csv(out / "runs.csv", index=False,
                                                  float_format="%.6f")
            for r in res.runs:
                _write_samples_csv(out / f"samples_s{r.subject:03d}_{r.position}.csv", r.samples,
                                   {"subject": r.subject, "condition": r.condition,
                                    "trajectory": r.trajectory})
        except OSError as exc:
            raise CLIError(f"--out: cannot write {out}: {exc}") from None
    if args.json:
        from study.simulation.virtual_subject import COHORT
        print(json.dumps({"n_subjects": res.n_subjects, "conditions": table,
                          "cohort": {"seed": args.seed, "traits": COHORT.to_dict()},
                          "elapsed_s": res.elapsed_s}))
        return 0
    _print_rmse_table(table, f"RMSE of d_m per condition, mean (SD) over {res.n_subjects} "
                             f"virtual subjects ({cs.source} controllers, v = {params.v} m/s); "
                             "paper: n = 16 people")
    print(f"{res.elapsed_s:.1f} s" + (f"; wrote {args.out}" if args.out else ""))
    return 0


def _pilot_server(args) -> int:
    import os
    from app.pilot_client import ServerPilotError, run_server_pilot
    if args.db:
        raise CLIError("--server and --db go separately (the server writes its own database)")
    token = os.environ.get("LISC_TOKEN")
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as exc:
            raise CLIError(f"--token-file: cannot read {args.token_file}: {exc.strerror}") \
                from None
    if not token:
        raise CLIError("--server: the experimenter token is needed: set LISC_TOKEN or "
                         "give --token-file")
    try:
        res = run_server_pilot(args.server, token=token, n_subjects=args.subjects,
                               study_id=args.study_id, seed=args.seed, prefix=args.prefix,
                               join=args.join)
    except ServerPilotError as exc:
        raise CLIError(f"--server: {exc}") from None
    print(json.dumps(res) if args.json else
          f"{len(res['subjects'])} of {args.subjects} virtual subjects finished on "
          f"{args.server} (study #{res['study_id']}) in {res['elapsed_s']:.1f} s"
          + (f"; errors: {res['errors']}" if res["errors"] else ""))
    return 0 if not res["errors"] else 1


def _pilot_db(args) -> int:
    import time
    from study.analysis.analyze import collect
    from study.protocol.designs import DesignFileError
    from study.simulation.pilot import run_pilot_db
    from study.protocol.service import create_study, load_study
    from study.storage import StoreError, describe, open_store
    import numpy as np
    config, toml_text = _study_config(args)
    try:
        store = open_store(args.db)
    except StoreError as exc:
        raise CLIError(f"--db: {exc}") from None
    try:
        sid = create_study(store=store, config=config, config_toml=toml_text)
    except DesignFileError as exc:
        raise CLIError(f"controllers: {exc}") from None
    study = load_study(store=store, study_id=sid)

    bar = progress(args)

    from study.simulation.pilot import PilotFaults
    faults = PilotFaults(interrupt=args.interrupt_rate, pause=args.pause_rate,
                         stale=args.stale_rate)      # each rate checked by `share`
    t0 = time.perf_counter()
    out = run_pilot_db(store=store, study=study, n_subjects=args.subjects, seed=args.seed,
                       progress=bar, faults=faults)
    elapsed = time.perf_counter() - t0
    bar.close()
    subs = collect(store=store, study_id=sid).subjects
    table = {}
    for c in study.config.conditions:
        v = [s.rmse[c] for s in subs.values() if c in s.rmse]
        table[c] = {"rmse_mean": float(np.mean(v)),
                    "rmse_sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0}
    if args.out:
        from study.outputs.export import export_csv
        try:
            export_csv(store=store, out_dir=args.out, study_id=sid)
        except OSError as exc:
            raise CLIError(f"--out: cannot write {args.out}: {exc}") from None
    store.close()
    if args.json:
        from study.simulation.virtual_subject import COHORT
        print(json.dumps({"n_subjects": args.subjects, "conditions": table,
                          "cohort": {"seed": args.seed, "traits": COHORT.to_dict()},
                          "elapsed_s": elapsed, "db": describe(args.db), "study_id": sid,
                          "faults": out["faults"]}))
        return 0
    _print_rmse_table(table, f"study #{sid} in {describe(args.db)}: {args.subjects} virtual subjects "
                             f"({study.controllers.source} controllers, v = {study.params.v} m/s)")
    print(f"{elapsed:.1f} s; next: lisc analyze --db {describe(args.db)}")
    return 0


def register(sub) -> None:
    s = sub.add_parser("simulate", help="one headless run with a virtual subject")
    s.add_argument("--condition", required=True, choices=["NC", "FISC", "LISC"])
    s.add_argument("--trajectory", required=True, choices=["step", "v"])
    s.add_argument("--design", default=None, help="design JSON (default: the published set)")
    s.add_argument("--seed", type=int, default=0, help="the virtual subject's seed")
    s.add_argument("--duration", type=positive_float, default=100.0, help="run length in s")
    s.add_argument("--out", default=None, help="write the samples as CSV")
    s.add_argument("--plot", default=None, help="write a PNG like the paper's figures")
    s.set_defaults(fn=cmd_simulate)

    p = sub.add_parser("pilot", help="a whole study with virtual subjects")
    p.add_argument("--subjects", type=positive_int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--design", default=None, help="design JSON (default: the published set)")
    p.add_argument("--duration", type=positive_float, default=100.0, help="run length in s")
    p.add_argument("--out", default=None, help="write CSV files into DIR")
    p.add_argument("--db", default=None, help="write into a study database: an SQLite file or "
                                                    "postgresql://user@host:port/db")
    p.add_argument("--study", default=None, help="study config TOML (with --db)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--server", default=None, metavar="URL",
                   help="drive a running lisc server (its HTTP API and subject websocket) "
                        "with the virtual subjects, in real time; token from LISC_TOKEN")
    p.add_argument("--token-file", default=None, help="with --server: the experimenter token")
    p.add_argument("--study-id", type=int, default=None, help="with --server: default newest")
    p.add_argument("--prefix", default="S", help="with --server: subject code prefix")
    p.add_argument("--join", action="store_true",
                   help="with --server: come through the study's enrolment link, all at "
                        "once, each with a participant id of its own (an online study)")
    for k, what in (("interrupt", "cut and repeated"), ("pause", "paused 2-10 s"),
                    ("stale", "with a stretch of stale input (invalid above the limit)")):
        p.add_argument(f"--{k}-rate", type=share, default=0.0, metavar="P",
                       help=f"with --db: the share of trial runs {what}")
    p.set_defaults(fn=cmd_pilot)
