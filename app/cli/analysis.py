"""``lisc study init``, ``lisc analyze``, ``lisc report``, ``lisc export``, ``lisc plan``:
a study's config, its statistics and what leaves the database."""
from __future__ import annotations

import contextlib
import json
from pathlib import Path

from .common import CLIError, existing_store, write_text

__all__ = ["register"]


def cmd_study_init(args) -> int:
    from study.protocol.config import DEFAULT_TOML
    p = Path(args.file)
    if p.exists() and not args.force:
        raise CLIError(f"{p} exists (use --force to overwrite)")
    write_text(p, DEFAULT_TOML, "file")
    print(f"wrote {p}: edit it, then `lisc serve --study {p}` or `lisc pilot --study {p} ...`")
    return 0


def _num(x, nd: int = 4) -> str:
    """A figure as the dashboard shows it: "–" where there is none (an SD of one subject)."""
    import math
    return "–" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _print_analysis(res) -> None:
    st_ = res.study
    print(f"study #{st_['id']} {st_['name']!r}: n = {res.n} complete of {res.n_enrolled} "
          f"({st_['controllers']} controllers, v = {st_['v']})")
    print(res.counterbalancing["note"])
    for e in res.excluded:
        print(f"  excluded {e.subject}: {e.text()}")
    print("\nRMSE of d_m, mean (SD) in m")
    for c, v in res.descriptives.items():
        print(f"  {c:5} {_num(v['mean'])} ({_num(v['sd'])})")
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


@contextlib.contextmanager
def _study_errors(out: str | None = None):
    """What reading a study can raise, as the one-line errors of the CLI: no such study names
    ``--study-id``, an unwritable output names ``--out``, the rest (too few subjects, a bad
    value) is said as it is."""
    from study.storage import StoreError
    try:
        yield
    except StoreError as exc:
        raise CLIError(f"--study-id: {exc}") from None
    except OSError as exc:
        if out is None:
            raise
        raise CLIError(f"--out: cannot write {out}: {exc}") from None
    except ValueError as exc:   # AnalysisError is one
        raise CLIError(str(exc)) from None


def cmd_analyze(args) -> int:
    from study.analysis.analyze import analyze
    store = existing_store(args.db)
    try:
        with _study_errors():
            res = analyze(store=store, study_id=args.study_id)
    finally:
        store.close()
    if args.json:
        print(json.dumps(res.to_dict(), indent=1))
    else:
        _print_analysis(res)
    return 0


def cmd_report(args) -> int:
    from study.outputs.report import build_report
    store = existing_store(args.db)
    try:
        with _study_errors():
            text = build_report(store=store, study_id=args.study_id)
    finally:
        store.close()
    write_text(args.out, text, "--out")
    print(f"wrote {args.out} ({len(text) // 1024} KiB)")
    return 0


def cmd_export(args) -> int:
    from study.outputs.export import ExportTargetError, export_csv
    store = existing_store(args.db)
    try:
        with _study_errors(out=args.out):
            try:
                paths = export_csv(store=store, out_dir=args.out, study_id=args.study_id,
                                   force=args.force, with_ids=args.with_ids,
                                   redact=args.redact)
            except ExportTargetError as exc:
                raise CLIError(f"--out: {exc}") from None
    finally:
        store.close()
    for p in paths:
        print(f"wrote {p}")
    return 0


def cmd_plan(args) -> int:
    from study.analysis.analyze import AnalysisError
    from study.analysis.planning import inputs_from_paper, inputs_from_pilot, plan, prereg_markdown
    from study.protocol.config import StudyConfig, load_config
    from study.protocol.fields import ConfigError
    try:
        cfg = load_config(args.study) if args.study else StudyConfig()
    except ConfigError as exc:
        raise CLIError(f"--study: {exc}") from None
    if args.source == "paper":
        inputs = inputs_from_paper()
    else:
        from study.storage import is_url
        if not is_url(args.source) and not Path(args.source).is_file():
            raise CLIError(f"--from: expected 'paper' or a pilot database, no such file: "
                             f"{args.source}")
        store = existing_store(args.source, "--from")
        try:
            inputs = inputs_from_pilot(store=store)
        except AnalysisError as exc:
            raise CLIError(f"--from {args.source}: {exc}") from None
        finally:
            store.close()
    try:
        p = plan(cfg, inputs, power=args.power)
    except ValueError as exc:
        raise CLIError(f"--power: {exc}") from None
    if args.prereg:
        write_text(args.prereg, prereg_markdown(cfg, p), "--prereg")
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


def register(sub) -> None:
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
        a.add_argument("--db", required=True, help="the study database: an SQLite file or "
                       "postgresql://user@host:port/db")
        a.add_argument("--study-id", type=int, default=None, help="default: the newest study")
        if name == "analyze":
            a.add_argument("--json", action="store_true")
        else:
            a.add_argument("--out", required=True)
        if name == "export":
            a.add_argument("--force", action="store_true",
                           help="write into a folder that is not empty (the bundle's own "
                                "files there are replaced; links are never followed)")
            a.add_argument("--with-ids", action="store_true",
                           help="add the online participants' platform ids (personal data; "
                                "by default only their keyed hash)")
            a.add_argument("--redact", action="store_true",
                           help="leave out the subjects' free-text notes")
        a.set_defaults(fn=fn)

    pl = sub.add_parser("plan", help="subjects needed for H1 and H2, before the study")
    pl.add_argument("--study", default=None, help="study config TOML (default: the defaults)")
    pl.add_argument("--from", dest="source", default="paper", metavar="paper|PILOT.db",
                    help="the effects to plan with: the paper's results, or a pilot database "
                         "(a file or postgresql://…)")
    pl.add_argument("--power", type=float, default=0.8,
                    help="the power to plan for (0.5 ≤ power < 1)")
    pl.add_argument("--json", action="store_true")
    pl.add_argument("--prereg", default=None, metavar="FILE.md",
                    help="also write a preregistration draft")
    pl.set_defaults(fn=cmd_plan)
