"""``lisc report``: one self-contained HTML file (inline SVG, no external resources)."""
from __future__ import annotations

import dataclasses
import datetime
import functools
import math
import json

import numpy as np

from controllers import PUBLISHED
from controllers.references import TrackConfig, make_track

from study import storage as st
from study.analysis.analyze import Analysis, analyze
from study.outputs.plots import paired_figure, run_figure, svg
from study.simulation.virtual_subject import COHORT_NOTE

__all__ = ["build_report"]

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
td.l,th.l{text-align:left}.dec{padding:.6em 1em;border-left:4px solid #888;background:#f8f8f8;
margin:.6em 0}.banner{position:fixed;top:0;left:0;right:0;background:#c0392b;color:#fff;
text-align:center;padding:.35em;font-weight:700;z-index:9}body.synthetic{padding-top:2.4em}
.yes{border-color:#2a7}.no{border-color:#c63}.figs{display:flex;flex-wrap:wrap;gap:1em}
.figs>div{flex:1 1 460px}svg{max-width:100%;height:auto}code{background:#f3f3f3;padding:0 .2em}
"""


def _f(x, nd=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"     # a missing figure (an SD of one subject): never a raw nan
    if isinstance(x, float):
        if x != 0 and (abs(x) < 10 ** -nd or abs(x) >= 1e5):
            return f"{x:.2e}"
        return f"{x:.{nd}f}"
    return str(x)


@functools.cache
def _env():
    """The Jinja2 environment (built once): autoescape on, so every text from the config, a
    subject or the experimenter is escaped; only the figures (SVG that matplotlib wrote from
    numbers and our own labels) are marked safe."""
    import jinja2
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("study.outputs", "templates"),
        autoescape=True, undefined=jinja2.StrictUndefined, trim_blocks=True,
        lstrip_blocks=True)
    env.globals["table"] = env.from_string(
        '{% macro table(header, rows, left=1) %}<table><tr>{% for c in header %}'
        '<th class="{{ "l" if loop.index0 < left else "" }}">{{ c }}</th>{% endfor %}</tr>'
        '{% for r in rows %}<tr>{% for c in r %}<td class="{{ "l" if loop.index0 < left '
        'else "" }}">{{ c }}</td>{% endfor %}</tr>{% endfor %}</table>{% endmacro %}'
    ).module.table
    return env


def _ci(iv, nd=3) -> str:
    """An interval as text: one-sided ones with their open end."""
    lo = "−∞" if iv.lo == float("-inf") else _f(iv.lo, nd)
    hi = "∞" if iv.hi == float("inf") else _f(iv.hi, nd)
    return f"{round(100 * iv.level, 1):g} % CI [{lo}, {hi}]"


def _h1(name, r, measure) -> dict:
    ok = r.supported
    es = "" if r.effect is None else f"; d_z = {_f(r.effect.dz, 2)}, {_ci(r.effect.ci, 2)}"
    return {"hyp": "H1", "name": name, "ok": ok, "text":
            f"LISC {'is' if ok else 'is not shown to be'} better than NC on {measure} "
            f"(one-tailed paired t-test, t({r.df}) = {_f(r.t)}, p = {_f(r.p, 4)}, "
            f"adjusted p = {_f(r.p_adjusted, 4)} against α = {_f(r.family_alpha, 3)} "
            f"({r.family}, {r.correction}); LISC − NC = {_f(r.mean_diff)} {r.unit}, "
            f"{_ci(r.ci)}{es}): H1 {r.decision}."}


def _h2(name, r, measure, unit) -> dict:
    ok = r.equivalent
    return {"hyp": "H2", "name": name, "ok": ok, "text":
            f"FISC and LISC {'are' if ok else 'are not shown to be'} equivalent on {measure} "
            f"within [{_f(r.low)}, {_f(r.upp)}] {unit} (paired TOST on FISC − LISC: "
            f"mean {_f(r.mean_diff)}, {_ci(r.ci)}, p = [{_f(r.p_lower, 4)}, "
            f"{_f(r.p_upper, 4)}]; equivalence needs both p < {_f(r.alpha, 3)}): "
            f"{r.decision}."}


def _tests_rows(res) -> list:
    h1, h2 = res.H1, res.H2
    rows = [["H1 t-test LISC < NC", f"t({h1.df}) = {_f(h1.t)}", _f(h1.p, 4),
             f"{_f(h1.mean_diff)} m, {_ci(h1.ci)}",
             "" if h1.effect is None else f"d_z = {_f(h1.effect.dz, 2)}, {_ci(h1.effect.ci, 2)}"]]
    if h1.wilcoxon is not None:
        rows.append(["beside it: Wilcoxon signed-rank", f"W = {_f(h1.wilcoxon.W)}",
                     _f(h1.wilcoxon.p, 4), "", f"Shapiro–Wilk on LISC − NC: W = "
                     f"{_f(h1.shapiro.W)}, p = {_f(h1.shapiro.p, 3)}"])
    rows.append(["H2 TOST FISC − LISC", f"t = {_f(h2.t_lower)}, {_f(h2.t_upper)}",
                 f"{_f(h2.p_lower, 4)}, {_f(h2.p_upper, 4)}",
                 f"{_f(h2.mean_diff)} m, {_ci(h2.ci)}",
                 "" if h2.effect is None else f"d_z = {_f(h2.effect.dz, 2)}, {_ci(h2.effect.ci, 2)}"
                 + ("" if h2.shapiro is None else f"; Shapiro–Wilk p = {_f(h2.shapiro.p, 3)}")])
    return rows


def _family_rows(res) -> list:
    return [[f.family.name, f.family.hypothesis, t.outcome, _f(t.p, 4), _f(t.p_adjusted, 4),
             f"{f.family.correction}, m = {f.family.m or len(f.family.outcomes)}",
             _f(f.family.alpha, 3), t.decision]
            for f in res.families for t in f.tests]


def _versions() -> list:
    import platform
    from importlib.metadata import PackageNotFoundError, version
    out = [["Python", platform.python_version()]]
    for pkg in ("lisc", "numpy", "scipy", "pandas", "statsmodels", "cvxpy", "clarabel",
                "fastapi", "viser", "jinja2", "matplotlib"):
        try:
            out.append([pkg, version(pkg)])
        except PackageNotFoundError:
            out.append([pkg, "not installed"])
    return out


def _git_commit() -> str | None:
    """The commit of the lisc source this report ran from, if it is a git checkout."""
    import subprocess
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (r.stdout.strip() + (" (with uncommitted changes)" if dirty else "")) \
        if r.returncode == 0 else None


def _db_sha256(store) -> str:
    """SHA-256 of the database: of an SQLite file, after folding its write-ahead log in when
    nothing else holds it (a live server may keep writing: the hash is of this moment); of
    a PostgreSQL database's contents (:func:`study.storage.copy.content_digest`), which has
    no file of its own."""
    if store.kind != "sqlite":
        from study.storage.copy import content_digest
        return content_digest(store)
    store.checkpoint()
    return file_sha256(store.db)


def file_sha256(path: str) -> str:
    """SHA-256 of a database file, read by a child process.

    Never by this one: closing any descriptor of a file releases every POSIX lock this
    process holds on it, SQLite's own included. A live server that hashed its database for
    a report lost its locks; the next program to open and close the database then took
    itself for the last user, folded the WAL in and deleted it under the server, whose
    later commits went to the deleted file (seen in issue 22's tests: a subject added after
    a report never reached the database)."""
    import subprocess
    import sys
    code = ("import hashlib, sys\nwith open(sys.argv[1], 'rb') as f:\n"
            "    print(hashlib.file_digest(f, 'sha256').hexdigest())")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                         text=True, timeout=600, check=True)
    return out.stdout.strip()


def _flow(res, subs) -> list:
    n_enr = len(subs)
    started = sum(1 for s in subs.values() if s.at_step not in ("consent",))
    rmse_ok = sum(1 for s in subs.values() if s.rmse_complete)
    q_ok = sum(1 for s in subs.values() if s.questionnaire_complete)
    both = sum(1 for s in subs.values() if s.complete)
    return [["enrolled", n_enr, ""],
            ["consented", started, f"{n_enr - started} not yet" if n_enr - started else ""],
            ["complete runs in every condition (RMSE tests)", rmse_ok, ""],
            ["every questionnaire (questionnaire tests)", q_ok, ""],
            ["complete", both, ""],
            *[[f"excluded: {e.subject}", "", e.text()] for e in res.excluded]]


def _quality_rows(runs, p99, limit: int = 400) -> tuple:
    """Per trial attempt: status, reason, samples, stale fraction, pauses, missed ticks,
    lateness p99. With more than ``limit`` attempts, only those with a finding."""
    t = runs[runs.kind == "trial"]
    issue = (~t.counted) | (t.paused_s.fillna(0) > 0) | (t.stale_samples.fillna(0) > 0) \
        | (t.missed_ticks.fillna(0) > 0)
    shown = t if len(t) <= limit else t[issue]
    import pandas as pd

    def num(v, nd):   # NULL in the database (runs recorded without quality figures): "–"
        return "–" if v is None or pd.isna(v) else _f(float(v), nd)
    rows = [[r.subject, r.condition, r.label, r.trajectory, r.attempt, r.status,
             "" if pd.isna(r.reason) else r.reason, r.n_samples, num(r.stale_fraction, 4), num(r.paused_s, 1),
             "–" if pd.isna(r.missed_ticks) else int(r.missed_ticks),
             num(None if p99.get(r.run_id) is None else 1000 * p99[r.run_id], 1),
             "yes" if r.counted else "no"]
            for r in shown.itertuples()]
    note = (f"All {len(t)} trial attempts." if len(t) <= limit else
            f"{len(shown)} of {len(t)} trial attempts: those not counted or with pauses, "
            "stale input or missed ticks.")
    return rows, note


def _assumption_rows(res) -> list:
    rows = []
    for name, o in (("RMSE", res.rmse), *res.questionnaire.items()):
        h1, h2 = o.H1, o.H2
        if h1 is None and h2 is None:
            continue
        rows.append([name,
                     "–" if h1 is None or h1.shapiro is None else
                     f"W = {_f(h1.shapiro.W)}, p = {_f(h1.shapiro.p, 3)}",
                     "–" if h1 is None else _f(h1.p, 4),
                     "–" if h1 is None or h1.wilcoxon is None else _f(h1.wilcoxon.p, 4),
                     "–" if h2 is None or h2.shapiro is None else
                     f"W = {_f(h2.shapiro.W)}, p = {_f(h2.shapiro.p, 3)}"])
    return rows


def _methods(res, study, cfg, runs) -> str:
    from study.protocol.hypotheses import families_of
    fams = "; ".join(f"{f.name} ({f.hypothesis} on {', '.join(f.outcomes)}: α = {f.alpha:g}, "
                     f"{f.correction}{'' if f.m is None else f' over m = {f.m}'})"
                     for f in families_of(cfg))
    trials = runs[runs.kind == "trial"]
    return (
        f"Within-subject design with three conditions (NC, FISC, LISC). Each subject saw "
        f"them under neutral labels drawn per subject (Controller A, B, C; the mapping is in "
        f"the subject table), in the order of a Williams design of 6 sequences, allocated in randomised "
        f"permuted blocks of 6. After {cfg.familiarisation_s:g} s of free practice, each "
        f"condition had one run of {cfg.run_s:g} s on each trajectory "
        f"({', '.join(cfg.trajectories)}; their order counterbalanced within each block), then the "
        f"questionnaire ({', '.join(i.id for i in cfg.items)}, 0–10). The controllers: "
        f"{study.controllers.source} set at v = {study.params.v} m/s, 25 Hz. n = {res.n} "
        f"complete subjects of {res.n_enrolled} enrolled; {len(trials)} trial attempts, of "
        f"which {int(trials.counted.sum())} counted. Outcome: the RMSE of the tip's lateral "
        f"error d_m per run, averaged over the trajectories of a condition; the items' "
        f"answers. Tests: H1 one-tailed paired t-tests (LISC vs NC), H2 paired TOST "
        f"(FISC − LISC) within RMSE [{cfg.tost_rmse[0]:g}, {cfg.tost_rmse[1]:g}] m and items "
        f"[{cfg.tost_items[0]:g}, {cfg.tost_items[1]:g}] points. Families: {fams}. Beside "
        f"each t-test: Shapiro–Wilk on the differences and a Wilcoxon signed-rank test; a "
        f"secondary linear mixed model of every counted run. Exclusions: a run with stale "
        f"input in more than {cfg.max_stale_fraction:.1%} of its samples is invalid and "
        f"repeated; incomplete subjects are left out of the tests they lack data for. "
        f"Software: lisc (versions below), scipy and statsmodels.")


def _mixed_rows(mm) -> list:
    return [[t[0], _f(t[1], 4), _f(t[2], 4), _f(t[3], 2), _f(t[4], 4),
             f"[{_f(t[5], 4)}, {_f(t[6], 4)}]"] for t in mm.terms]


def build_report(*, store: st.Store, study_id: int | None = None,
                 analysis: Analysis | None = None) -> str:
    """The report as an HTML string (``study/outputs/templates/report.html``, Jinja2,
    autoescaped). It reports ``analysis`` (default: :func:`analyze` of the study) and reads
    from the store only what the analysis does not hold: samples, run timing, audit events.
    """
    from markupsafe import Markup
    res = analysis if analysis is not None else analyze(store=store, study_id=study_id)
    if res.data is None:
        raise ValueError("build_report needs an Analysis made by analyze() (with its data)")
    sid = res.study["id"]
    study, subs = res.data.study, res.data.subjects
    cfg, cs = study.config, study.controllers
    conds = list(cfg.conditions)
    decisions = []
    if res.H1 is not None:
        decisions.append(_h1("RMSE", res.H1, "the manipulator RMSE"))
    if res.H2 is not None:
        decisions.append(_h2("RMSE", res.H2, "the manipulator RMSE", "m"))
    for it in cfg.items:
        q = res.questionnaire[it.id]
        if q.H1 is not None:
            decisions.append(_h1(it.id, q.H1, f"{it.id} ({it.text})"))
        if q.H2 is not None:
            decisions.append(_h2(it.id, q.H2, it.id, "points"))
    p = study.params
    subject_rows = [
        [s.code, s.sequence_index, " → ".join(s.order),
         ", ".join(f"{c}: {s.labels[c]}" for c in conds),
         "; ".join(f"{c}: {'/'.join(s.trajectories[c])}" for c in conds),
         "complete" if s.complete else s.exclusion().text()]
        for s in res.data.in_enrolment_order()]
    pub = dict(zip(("NC", "FISC", "LISC"), PUBLISHED.rmse))
    d = res.descriptives
    rm = res.data.rmse_complete()
    q_rows, q_figs = [], []
    for it in cfg.items:
        q = res.questionnaire[it.id]
        pq = {"Q1": PUBLISHED.q1, "Q2": PUBLISHED.q2, "Q3": PUBLISHED.q3}.get(it.id)
        q_rows.append([f"{it.id} {it.text} (0 {it.low} – 10 {it.high})",
                       *[f"{_f(q.descriptives[c]['mean'], 2)} "
                         f"({_f(q.descriptives[c]['sd'], 2)})" for c in conds],
                       (" / ".join(f"{m:.2f}" for m, _ in pq) if pq else "–"),
                       _f(q.H1.p, 4) if q.H1 is not None else "–",
                       (f"{_f(q.H2.p_lower, 3)}, {_f(q.H2.p_upper, 3)}"
                        if q.H2 is not None else "–")])
        vals = {c: {k: a[k][it.id] for k in conds}
                for c, a in res.data.answers_complete().items()}
        if vals:
            q_figs.append(Markup(svg(paired_figure(vals, conds, ylabel="answer (0–10)",
                                                   title=it.id))))
    dq = res.data_quality
    counts = ", ".join(f"{k} {v}" for k, v in sorted(dq.by_status.items()))
    example_note, example_figs = _examples(store, sid, study, subs, conds)
    from study.analysis.mixed_model import fit_mixed_model
    from study.analysis.tables import runs_frame
    runs = runs_frame(store=store, study_id=sid)
    p99 = st.lateness_p99(store=store, run_ids=runs[runs.kind == "trial"].run_id.tolist())
    quality_rows, quality_note = _quality_rows(runs, p99)
    counted = runs[runs.counted]
    mm = fit_mixed_model(counted, trajectories=cfg.trajectories) if len(counted) else None
    virtual = {e.subject_id for e in st.list_events(store=store)
               if e.kind == "virtual_subject" and e.study_id == sid}
    n_virtual = sum(1 for s in st.list_subjects(store=store, study_id=sid) if s.id in virtual)
    ctx = {
        "css": Markup(_CSS), "name": cfg.name, "sid": sid, "n": res.n,
        "n_enrolled": res.n_enrolled,
        "generated": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "not_tested": res.tests_note if res.H1 is None else None,
        "decisions": decisions, "source": cs.source,
        "params": f"v = {p.v} m/s; L = {p.L} m, α_e = {p.alpha_e} rad, a_e = {p.a_e} m",
        "gains": [["K_NC on [d_v, dθ]", _f(np.round(cs.K_NC, 3).tolist())],
                  ["K_FI on x", _f(np.round(cs.K_FI, 3).tolist())],
                  ["Ξ_a", _f(np.round(cs.Xi_a, 3).ravel().tolist())],
                  ["Ξ_h", _f(np.round(cs.Xi_h, 3).tolist())],
                  ["K_LI on [d_v, dθ, u_a, x_κ]", _f(np.round(cs.K_LI, 2).tolist())],
                  ["how K_LI was made", cs.lisc_note or "not recorded (a design file before "
                                                        "lisc 21: mismatch objective, lagged)"],
                  ["LISC's integrator", cs.lisc_update]],
        "protocol": (f"Within-subject; familiarisation {cfg.familiarisation_s:g} s, then per "
                     f"condition one run per trajectory type ({', '.join(cfg.trajectories)}, "
                     f"{cfg.run_s:g} s each) and the questionnaire. Condition order: Williams "
                     "design (6 sequences) allocated in randomised permuted blocks of 6 slots "
                     "(a withdrawn subject's slot goes to the next enrolled); course orders "
                     "counterbalanced within each block. "
                     f"{res.counterbalancing['note']}. Subjects saw only neutral labels; "
                     "the mapping below is the experimenter's."),
        "subject_rows": subject_rows,
        "carry_rows": [[k, v] for k, v in res.counterbalancing["carryover"].items()],
        "position_rows": [[c, *v] for c, v in res.counterbalancing["positions"].items()],
        "course_rows": [[c, o, n] for c, v in res.counterbalancing.get("course_orders", {}).items()
                        for o, n in v.items()],
        "excluded": "; ".join(f"{e.subject}: {e.text()}" for e in res.excluded),
        "hypotheses": ("H1: LISC better than NC, one-tailed paired t-tests. H2: FISC and "
                       "LISC equivalent, paired TOST with the declared bounds RMSE "
                       f"[{cfg.tost_rmse[0]:g}, {cfg.tost_rmse[1]:g}] m and the items "
                       f"[{cfg.tost_items[0]:g}, {cfg.tost_items[1]:g}] points on FISC − "
                       "LISC; equivalence requires both one-sided p-values below α. Each "
                       "test belongs to one declared family, whose correction sets the "
                       "adjusted p compared with the family's α (table below). Every test "
                       "reports its mean difference with a CI at its own level (one-sided "
                       "1 − α for H1, 1 − 2α for a TOST) and d_z with a CI at the same level."),
        "justification": cfg.bounds_justification,
        "family_rows": _family_rows(res),
        "rmse_header": ["", *conds],
        "rmse_rows": [["mean (SD), m, ours",
                       *[f"{_f(d[c]['mean'])} ({_f(d[c]['sd'])})" for c in conds]],
                      ["paper, n = 16", *[f"{pub[c][0]:.3f} ({pub[c][1]:.3f})" for c in conds]]],
        "tests_rows": _tests_rows(res) if res.H1 is not None else None,
        "rmse_figs": [Markup(svg(paired_figure(
            rm, conds, ylabel="RMSE of d_m / m",
            title="RMSE per subject (lines pair a subject's conditions)")))] if rm else [],
        "q_header": ["item", *[f"{c} mean (SD)" for c in conds], "paper means", "H1 p",
                     "H2 p (lower, upper)"],
        "q_rows": q_rows, "q_figs": q_figs,
        "quality": (f"{dq.attempts} trial attempts ({counts}); only complete attempts enter "
                    "the analysis (the latest of each subject, condition and track). A run with "
                    f"stale input in more than {dq.max_stale_fraction:.1%} of its samples is "
                    f"invalid and was repeated. Over all attempts: {dq.stale_samples} of "
                    f"{dq.samples} samples had stale input, {_f(dq.paused_s, 1)} s paused, "
                    f"{dq.missed_ticks} missed ticks, {dq.dropped_inputs} out-of-order "
                    "input messages dropped."),
        "not_counted": [[v if v is not None else "–" for v in dataclasses.astuple(r)]
                        for r in dq.not_counted],
        "example_note": example_note, "example_figs": example_figs,
        "results_json": json.dumps(res.to_dict(), indent=1),
        "synthetic": (None if not n_virtual else
                      "synthetic subjects (lisc pilot): not evidence about people"
                      + ("" if n_virtual == len(subs) else
                         f" ({n_virtual} of {len(subs)} subjects are synthetic)")),
        "cohort_note": COHORT_NOTE if n_virtual else None,
        "methods": _methods(res, study, cfg, runs),
        "flow_rows": _flow(res, subs),
        "quality_rows": quality_rows, "quality_note": quality_note,
        "assumption_rows": _assumption_rows(res),
        "mixed": mm, "mixed_rows": _mixed_rows(mm) if mm else None,
        "versions": _versions(), "commit": _git_commit(), "db_sha256": _db_sha256(store),
        "db_path": store.where,
        "db_hash_of": "file" if store.kind == "sqlite" else "contents",
    }
    return _env().get_template("report.html").render(**ctx)


def _examples(store, sid, study, subs, conds):
    """One run per condition of the first complete subject, on the first track type."""
    from markupsafe import Markup
    cfg = study.config
    first = next((s.code for s in sorted(subs.values(), key=lambda s: s.idx)
                  if s.rmse_complete), None)
    if first is None:
        return None, []
    sub_id = next(s.id for s in st.list_subjects(store=store, study_id=sid)
                  if s.code == first)
    runs = [r for r in st.list_runs(store=store, subject_id=sub_id)
            if r.kind == "trial" and r.status == "complete"
            and r.trajectory == cfg.trajectories[0]]
    track = make_track(TrackConfig(kind=cfg.trajectories[0], duration=cfg.run_s,
                                   v=study.params.v))
    figs = []
    for c in conds:
        rr = [r for r in runs if r.condition == c]
        if not rr:
            continue
        r = max(rr, key=lambda r: r.attempt)
        samples = st.get_samples(store=store, run_id=r.id)
        if len(samples) == 0:
            continue
        figs.append(Markup(svg(run_figure(track, samples,
                                          title=f"{first}, {c}, {r.trajectory} track, "
                                                f"RMSE {r.rmse:.3f} m"))))
    return (f"Subject {first}, the {cfg.trajectories[0]} track, one run per condition.", figs)
