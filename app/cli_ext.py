"""Subcommands for simulation and studies (registered by :mod:`app.cli`)."""
from __future__ import annotations

import argparse
import csv
import json
import signal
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
    from study.virtual_subject import draw_cohort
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
            from study.plots import plot_run
            plot_run(track, loop.samples, args.plot,
                     title=f"{args.condition}, {args.trajectory} track, RMSE {loop.rmse():.3f} m")
            print(f"wrote {args.plot}")
    except OSError as exc:
        raise _cli_error(f"cannot write output: {exc}") from None
    return 0


def _existing_store(path):
    from study.store import StoreError, open_store
    if not Path(path).is_file():
        raise _cli_error(f"--db: no such database: {path}")
    try:
        return open_store(path)
    except StoreError as exc:
        raise _cli_error(f"--db: {exc}") from None


def _study_config(args):
    from study.config import ConfigError, StudyConfig, load_config
    if args.study:
        try:
            return load_config(args.study), Path(args.study).read_text()
        except ConfigError as exc:
            raise _cli_error(f"--study: {exc}") from None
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
    from study.pilot import run_pilot
    if args.subjects < 1:
        raise _cli_error("--subjects: expected at least 1")
    if args.server:
        return _pilot_server(args)
    if args.db:
        return _pilot_db(args)
    cs, params = _controllers(args)

    bar = _progress(args)

    res = run_pilot(args.subjects, cs, params, seed=args.seed, duration=args.duration,
                    progress=bar)
    bar.close()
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
        from study.virtual_subject import COHORT
        print(json.dumps({"n_subjects": res.n_subjects, "conditions": table,
                          "cohort": {"seed": args.seed, "traits": COHORT.to_dict()},
                          "elapsed_s": res.elapsed_s}))
        return 0
    _print_rmse_table(table, f"RMSE of d_m per condition, mean (SD) over {res.n_subjects} "
                             f"virtual subjects ({cs.source} controllers, v = {params.v} m/s); "
                             "paper: n = 16 people")
    print(f"{res.elapsed_s:.1f} s" + (f"; wrote {args.out}" if args.out else ""))
    return 0


def _progress(args):
    """A ``(done, total)`` callback drawing a tqdm bar of runs on stderr (none with --json);
    ``.close()`` ends it."""
    from tqdm import tqdm
    state = {"bar": None}

    def cb(done, total):
        if args.json:
            return
        if state["bar"] is None:
            state["bar"] = tqdm(total=total, unit="run", file=sys.stderr, leave=False,
                                dynamic_ncols=True)
        state["bar"].update(done - state["bar"].n)

    def close():
        if state["bar"] is not None:
            state["bar"].close()
    cb.close = close
    return cb


def _pilot_server(args) -> int:
    import os
    from app.pilot_client import ServerPilotError, run_server_pilot
    if args.db:
        raise _cli_error("--server and --db go separately (the server writes its own database)")
    token = os.environ.get("LISC_TOKEN")
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as exc:
            raise _cli_error(f"--token-file: cannot read {args.token_file}: {exc.strerror}") \
                from None
    if not token:
        raise _cli_error("--server: the experimenter token is needed: set LISC_TOKEN or "
                         "give --token-file")
    try:
        res = run_server_pilot(args.server, token=token, n_subjects=args.subjects,
                               study_id=args.study_id, seed=args.seed, prefix=args.prefix)
    except ServerPilotError as exc:
        raise _cli_error(f"--server: {exc}") from None
    print(json.dumps(res) if args.json else
          f"{len(res['subjects'])} of {args.subjects} virtual subjects finished on "
          f"{args.server} (study #{res['study_id']}) in {res['elapsed_s']:.1f} s"
          + (f"; errors: {res['errors']}" if res["errors"] else ""))
    return 0 if not res["errors"] else 1


def _pilot_db(args) -> int:
    import time
    from study.analysis import collect
    from study.designs import DesignFileError
    from study.pilot import run_pilot_db
    from study.service import create_study, load_study
    from study.store import StoreError, open_store
    import numpy as np
    config, toml_text = _study_config(args)
    try:
        store = open_store(args.db)
    except StoreError as exc:
        raise _cli_error(f"--db: {exc}") from None
    try:
        sid = create_study(store=store, config=config, config_toml=toml_text)
    except DesignFileError as exc:
        raise _cli_error(f"controllers: {exc}") from None
    study = load_study(store=store, study_id=sid)

    bar = _progress(args)

    from study.pilot import PilotFaults
    try:
        faults = PilotFaults(interrupt=args.interrupt_rate, pause=args.pause_rate,
                             stale=args.stale_rate)
    except ValueError as exc:
        raise _cli_error(f"--{str(exc).split(':')[0]}-rate: {str(exc).split(': ', 1)[1]}") from None
    t0 = time.perf_counter()
    out = run_pilot_db(store=store, study=study, n_subjects=args.subjects, seed=args.seed,
                       progress=bar, faults=faults)
    elapsed = time.perf_counter() - t0
    bar.close()
    subs = collect(store=store, study_id=sid)["subjects"]
    table = {}
    for c in study.config.conditions:
        v = [s["rmse"][c] for s in subs.values() if c in s["rmse"]]
        table[c] = {"rmse_mean": float(np.mean(v)),
                    "rmse_sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0}
    if args.out:
        from study.export import export_csv
        try:
            export_csv(store=store, out_dir=args.out, study_id=sid)
        except OSError as exc:
            raise _cli_error(f"--out: cannot write {args.out}: {exc}") from None
    store.close()
    if args.json:
        from study.virtual_subject import COHORT
        print(json.dumps({"n_subjects": args.subjects, "conditions": table,
                          "cohort": {"seed": args.seed, "traits": COHORT.to_dict()},
                          "elapsed_s": elapsed, "db": args.db, "study_id": sid,
                          "faults": out["faults"]}))
        return 0
    _print_rmse_table(table, f"study #{sid} in {args.db}: {args.subjects} virtual subjects "
                             f"({study.controllers.source} controllers, v = {study.params.v} m/s)")
    print(f"{elapsed:.1f} s; next: lisc analyze --db {args.db}")
    return 0


def cmd_study_init(args) -> int:
    from study.config import DEFAULT_TOML
    p = Path(args.file)
    if p.exists() and not args.force:
        raise _cli_error(f"{p} exists (use --force to overwrite)")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(DEFAULT_TOML)
    except OSError as exc:
        raise _cli_error(f"cannot write {p}: {exc}") from None
    print(f"wrote {p}: edit it, then `lisc serve --study {p}` or `lisc pilot --study {p} ...`")
    return 0


def _print_analysis(res) -> None:
    st_ = res.study
    print(f"study #{st_['id']} {st_['name']!r}: n = {res.n} complete of {res.n_enrolled} "
          f"({st_['controllers']} controllers, v = {st_['v']})")
    print(res.counterbalancing["note"])
    for e in res.excluded:
        print(f"  excluded {e['subject']}: missing {', '.join(e['missing'])}")
    print("\nRMSE of d_m, mean (SD) in m")
    for c, v in res.descriptives.items():
        print(f"  {c:5} {v['mean']:.4f} ({v['sd']:.4f})")
    if res.H1 is None and res.H2 is None:
        print(f"\n{res.tests_note or 'no test is declared for RMSE'}")
    for name, o in (("RMSE", res.rmse), *res.questionnaire.items()):
        h1, h2 = o.H1, o.H2
        if h1 is None and h2 is None:
            if name != "RMSE":
                print(f"{name}: n = {o.n}, not tested")
            continue
        print(f"\n{name} ({o.unit})")
        if h1 is not None:
            es = "" if h1.effect is None else f", d_z = {h1.effect.dz:.2f} (≥ {h1.effect.ci.lo:.2f})"
            side = f"≤ {h1.ci.hi:.4g}" if h1.alternative == "less" else f"≥ {h1.ci.lo:.4g}"
            print(f"  H1 LISC better than NC: t({h1.df}) = {h1.t:.3f}, p = {h1.p:.3g}, adjusted "
                  f"p = {h1.p_adjusted:.3g} vs α = {h1.family_alpha:g} ({h1.family}, "
                  f"{h1.correction}) → {h1.decision}; LISC − NC = {h1.mean_diff:.4g}, "
                  f"{100 * h1.ci.level:.4g} % CI {side}{es}")
        if h2 is not None:
            print(f"  H2 FISC ≡ LISC within [{h2.low:g}, {h2.upp:g}]: p = ({h2.p_lower:.3g}, "
                  f"{h2.p_upper:.3g}), {100 * h2.ci.level:.4g} % CI [{h2.ci.lo:.4f}, "
                  f"{h2.ci.hi:.4f}], α = {h2.alpha:g} → {h2.decision}")


def cmd_analyze(args) -> int:
    from study.store import StoreError
    from study.analysis import AnalysisError, analyze
    store = _existing_store(args.db)
    try:
        res = analyze(store=store, study_id=args.study_id)
    except (AnalysisError, ValueError) as exc:
        raise _cli_error(str(exc)) from None
    except StoreError as exc:
        raise _cli_error(f"--study-id: {exc}") from None
    if args.json:
        print(json.dumps(res.to_dict(), indent=1))
    else:
        _print_analysis(res)
    return 0


def cmd_report(args) -> int:
    from study.store import StoreError
    from study.analysis import AnalysisError
    from study.report import build_report
    store = _existing_store(args.db)
    try:
        text = build_report(store=store, study_id=args.study_id)
    except (AnalysisError, ValueError) as exc:
        raise _cli_error(str(exc)) from None
    except StoreError as exc:
        raise _cli_error(f"--study-id: {exc}") from None
    try:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    except OSError as exc:
        raise _cli_error(f"--out: cannot write {args.out}: {exc}") from None
    print(f"wrote {args.out} ({len(text) // 1024} KiB)")
    return 0


def cmd_export(args) -> int:
    from study.store import StoreError
    from study.export import export_csv
    store = _existing_store(args.db)
    try:
        paths = export_csv(store=store, out_dir=args.out, study_id=args.study_id)
    except StoreError as exc:
        raise _cli_error(f"--study-id: {exc}") from None
    except OSError as exc:
        raise _cli_error(f"--out: cannot write {args.out}: {exc}") from None
    except ValueError as exc:
        raise _cli_error(str(exc)) from None
    for p in paths:
        print(f"wrote {p}")
    return 0


def cmd_plan(args) -> int:
    from study.analysis import AnalysisError
    from study.planning import inputs_from_paper, inputs_from_pilot, plan, prereg_markdown
    from study.config import ConfigError, StudyConfig, load_config
    try:
        cfg = load_config(args.study) if args.study else StudyConfig()
    except ConfigError as exc:
        raise _cli_error(f"--study: {exc}") from None
    if args.source == "paper":
        inputs = inputs_from_paper()
    else:
        if not Path(args.source).is_file():
            raise _cli_error(f"--from: expected 'paper' or a pilot database, no such file: "
                             f"{args.source}")
        from study.store import StoreError, open_store
        try:
            store = open_store(args.source)
        except StoreError as exc:
            raise _cli_error(f"--from: {exc}") from None
        try:
            inputs = inputs_from_pilot(store=store)
        except AnalysisError as exc:
            raise _cli_error(f"--from {args.source}: {exc}") from None
        finally:
            store.close()
    try:
        p = plan(cfg, inputs, power=args.power)
    except ValueError as exc:
        raise _cli_error(f"--power: {exc}") from None
    if args.prereg:
        try:
            Path(args.prereg).write_text(prereg_markdown(cfg, p))
        except OSError as exc:
            raise _cli_error(f"--prereg: cannot write {args.prereg}: {exc.strerror}") from None
    if args.json:
        d = p.to_dict()
        print(json.dumps(d, indent=1))
    else:
        d = p.to_dict()
        print(f"planning inputs ({d['source']}): {d['derivation']}")
        h1, h2 = d["H1"], d["H2"]
        print(f"H1 (RMSE, one-tailed paired t-test at α = {h1['alpha']:g}, d_z = "
              f"{h1['d_z']:.3f}): n = {h1['n']} for power {h1['power']:g}")
        print(f"H2 (RMSE, paired TOST at α = {h2['alpha']:g} within {h2['bounds']} m, true "
              f"difference {h2['mean_diff']:.3f} m, SD {h2['sd_diff']:.3f} m): n = {h2['n']} "
              f"for power {h2['power']:g} ({h2['method']})")
        if args.prereg:
            print(f"wrote {args.prereg}")
    return 0


def cmd_serve(args) -> int:
    import uvicorn
    from app.config import Settings, experimenter_token
    from app.main import create_app
    from study.config import ConfigError, load_config
    from study.designs import DesignFileError, load_controller_set
    cfg = None
    if args.study:
        try:
            cfg = load_config(args.study)
            load_controller_set(cfg.controllers, v=cfg.v)   # the design file must load now
        except ConfigError as exc:
            raise _cli_error(f"--study: {exc}") from None
        except DesignFileError as exc:
            raise _cli_error(f"--study {args.study}: controllers: {exc}") from None
    parent = Path(args.db).parent
    if parent.exists() and not parent.is_dir():
        raise _cli_error(f"--db: {parent} is a file, not a folder; the database goes in a "
                         "folder (it is created if missing)")
    from study.store import DatabaseInUse, lock_database
    try:
        # Held until the process ends (the kernel drops it on kill -9): a second server on
        # the same database would mark this one's live runs interrupted under it.
        db_lock = lock_database(args.db)
    except DatabaseInUse as exc:
        raise _cli_error(str(exc)) from None
    except OSError as exc:
        raise _cli_error(f"--db: cannot use {args.db}: {exc.strerror}") from None
    if (args.tls_cert is None) != (args.tls_key is None):
        raise _cli_error("--tls-cert and --tls-key go together")
    for opt, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path is not None and not Path(path).is_file():
            raise _cli_error(f"{opt}: no such file: {path}")
    _check_port_free(args.host, args.port)
    if not args.no_viewer:
        _check_port_free("127.0.0.1", args.viewer_port, option="--viewer-port")
    if cfg is not None:
        _check_same_study(args.db, args.study, cfg)
    settings = Settings(host=args.host, port=args.port, db=args.db, study=args.study,
                        viewer=not args.no_viewer, viewer_port=args.viewer_port,
                        countdown_s=args.countdown, state_every=args.state_every,
                        max_body=args.max_body)
    try:
        token = experimenter_token(settings)
    except (ValueError, OSError) as exc:
        raise _cli_error(str(exc)) from None
    shown = "localhost" if args.host in ("127.0.0.1", "0.0.0.0", "::") else args.host
    scheme = "https" if args.tls_cert else "http"
    print(f"lisc: dashboard {scheme}://{shown}:{args.port}/login?token={token}", flush=True)
    print(f"lisc: database {args.db} (token in {Path(args.db).with_name('lisc-token.txt')} "
          f"unless LISC_TOKEN is set)", flush=True)
    # uvicorn re-raises a captured SIGTERM after its graceful shutdown, with the handler
    # found at start: that one exits 0, so a stop that was asked for and done exits 0; a
    # SIGTERM before uvicorn has taken over (while the app starts) stops the start.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    # A SIGTERM waits at most 0.5 s for open connections before the app's own bounded
    # shutdown (the viewer's and subjects' sockets would otherwise hold it for seconds).
    import logging
    from app.security import RedactTokens
    logging.getLogger("uvicorn.access").addFilter(RedactTokens())
    # Forwarded headers (X-Forwarded-For, -Proto) only from the named proxy: trusting them
    # from anyone let a client pick the address the login backoff counts against.
    proxy = {"proxy_headers": bool(args.forwarded_allow_ips),
             "forwarded_allow_ips": args.forwarded_allow_ips or None}
    tls = {"ssl_certfile": args.tls_cert, "ssl_keyfile": args.tls_key} if args.tls_cert else {}
    from app.limits import header_timeout_protocol
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning",
                ws_max_size=65536, ws_per_message_deflate=False, timeout_graceful_shutdown=0.5,
                timeout_keep_alive=5, http=header_timeout_protocol(10.0), **proxy, **tls)
    db_lock.release()
    return 0


def _exit_on_sigterm(*_) -> None:
    raise SystemExit(0)


def _check_same_study(db: str, path: str, cfg) -> None:
    """``--study`` names the study to create in a new database. On a database that already
    holds studies it must be one of them (the server would otherwise ignore it)."""

    from study import store as st
    from study.config import StudyConfig
    if not Path(db).is_file():
        return
    store = st.open_store(db)
    try:
        rows = st.list_studies(store=store)
    finally:
        store.close()
    if not rows:
        return
    for r in rows:
        if StudyConfig.from_dict(r.config) == cfg:
            print(f"lisc: --study {path} is study #{r.id} {r.name!r} in {db}", flush=True)
            return
    last = rows[-1]
    raise _cli_error(f"--study: {path} differs from the study already in {db} "
                     f"(#{last['id']} {last['name']!r}); use another --db for a new study, "
                     "or add it from the dashboard (New study)")


def _check_port_free(host: str, port: int, option: str = "--host/--port") -> None:
    """One line if the port is taken (before an address that would belong to nothing is
    printed)."""
    import errno
    import socket
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(fam, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError as exc:
        prefix = "" if option == "--host/--port" else f"{option}: "
        raise _cli_error(f"{prefix}port {port} is in use" if exc.errno == errno.EADDRINUSE
                         else f"{option}: cannot listen on {host}:{port}: {exc.strerror}"
                         ) from None
    finally:
        s.close()


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def register(sub) -> None:
    sv = sub.add_parser("serve", help="the web app: subject pages, dashboard, 3D view")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--db", default="data/lisc.db")
    sv.add_argument("--study", default=None, help="study TOML to create if the db has none")
    sv.add_argument("--viewer-port", type=int, default=8081,
                    help="the 3D view's internal port, on 127.0.0.1 only (the app relays it)")
    sv.add_argument("--max-body", type=_positive_int, default=1 << 20, metavar="BYTES",
                    help="largest HTTP request body (413 beyond; default 1 MiB)")
    sv.add_argument("--forwarded-allow-ips", default=None, metavar="IPS",
                    help="trust X-Forwarded-* only from these proxy addresses (default: none)")
    sv.add_argument("--tls-cert", default=None, help="serve HTTPS with this certificate (PEM)")
    sv.add_argument("--tls-key", default=None, help="… and this private key (PEM)")
    sv.add_argument("--no-viewer", action="store_true", help="no 3D view (state only)")
    sv.add_argument("--countdown", type=float, default=3.0, help="seconds before each run")
    sv.add_argument("--state-every", type=_positive_int, default=5, metavar="N",
                    help="send the subject's state every N ticks (default 5: 5 Hz)")
    sv.set_defaults(fn=cmd_serve)

    si = sub.add_parser("study", help="study configuration")
    si_sub = si.add_subparsers(dest="study_command", required=True)
    init = si_sub.add_parser("init", help="write a documented default study config (TOML)")
    init.add_argument("file")
    init.add_argument("--force", action="store_true")
    init.set_defaults(fn=cmd_study_init)

    for name, fn, hlp in (("analyze", cmd_analyze, "tables and hypothesis decisions"),
                          ("report", cmd_report, "a self-contained HTML report"),
                          ("export", cmd_export, "CSV files of the whole study")):
        a = sub.add_parser(name, help=hlp)
        a.add_argument("--db", required=True)
        a.add_argument("--study-id", type=int, default=None, help="default: the newest study")
        if name == "analyze":
            a.add_argument("--json", action="store_true")
        else:
            a.add_argument("--out", required=True)
        a.set_defaults(fn=fn)

    pl = sub.add_parser("plan", help="subjects needed for H1 and H2, before the study")
    pl.add_argument("--study", default=None, help="study config TOML (default: the defaults)")
    pl.add_argument("--from", dest="source", default="paper", metavar="paper|PILOT.db",
                    help="the effects to plan with: the paper's results, or a pilot database")
    pl.add_argument("--power", type=float, default=0.8)
    pl.add_argument("--json", action="store_true")
    pl.add_argument("--prereg", default=None, metavar="FILE.md",
                    help="also write a preregistration draft")
    pl.set_defaults(fn=cmd_plan)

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
    p.add_argument("--out", default=None, help="write CSV files into DIR")
    p.add_argument("--db", default=None, help="write into a study database (SQLite)")
    p.add_argument("--study", default=None, help="study config TOML (with --db)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--server", default=None, metavar="URL",
                   help="drive a running lisc server (its HTTP API and subject websocket) "
                        "with the virtual subjects, in real time; token from LISC_TOKEN")
    p.add_argument("--token-file", default=None, help="with --server: the experimenter token")
    p.add_argument("--study-id", type=int, default=None, help="with --server: default newest")
    p.add_argument("--prefix", default="S", help="with --server: subject code prefix")
    for k, what in (("interrupt", "cut and repeated"), ("pause", "paused 2-10 s"),
                    ("stale", "with a stretch of stale input (invalid above the limit)")):
        p.add_argument(f"--{k}-rate", type=float, default=0.0, metavar="P",
                       help=f"with --db: the share of trial runs {what}")
    p.set_defaults(fn=cmd_pilot)
