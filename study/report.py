"""``lisc report``: one self-contained HTML file (inline SVG, no external resources)."""
from __future__ import annotations

import datetime
import html
import json

import numpy as np

from controllers import PUBLISHED
from controllers.references import TrackConfig, make_track

from . import store as st
from .analysis import analyze, collect
from .plots import paired_figure, run_figure, svg

__all__ = ["build_report"]

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
td.l,th.l{text-align:left}.dec{padding:.6em 1em;border-left:4px solid #888;background:#f8f8f8;
margin:.6em 0}.yes{border-color:#2a7}.no{border-color:#c63}.figs{display:flex;flex-wrap:wrap;gap:1em}
.figs>div{flex:1 1 460px}svg{max-width:100%;height:auto}code{background:#f3f3f3;padding:0 .2em}
"""


def _f(x, nd=3):
    if x is None:
        return "–"
    if isinstance(x, float):
        if x != 0 and (abs(x) < 10 ** -nd or abs(x) >= 1e5):
            return f"{x:.2e}"
        return f"{x:.{nd}f}"
    return html.escape(str(x))


def _table(header, rows, left=1):
    h = "".join(f'<th class="{"l" if i < left else ""}">{html.escape(str(c))}</th>'
                for i, c in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{c}</td>'
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _sentence_h1(name, r, measure):
    ok = r["accepted"]
    return (f'<div class="dec {"yes" if ok else "no"}"><b>H1 ({name})</b>: LISC '
            f'{"is" if ok else "is not shown to be"} better than NC on {measure} '
            f"(one-tailed paired t-test, t({r['df']}) = {_f(r['t'])}, p = {_f(r['p'], 4)}, "
            f"α = {_f(r['alpha'], 3)} after Bonferroni): H1 {'accepted' if ok else 'rejected'}.</div>")


def _sentence_h2(name, r, measure, unit):
    ok = r["equivalent"]
    ci = r.get("ci90") or r.get("ci")
    return (f'<div class="dec {"yes" if ok else "no"}"><b>H2 ({name})</b>: FISC and LISC '
            f'{"are" if ok else "are not shown to be"} equivalent on {measure} within '
            f"[{_f(r['low'])}, {_f(r['upp'])}] {unit} (paired TOST on FISC − LISC: mean "
            f"{_f(r['mean_diff'])}, {round(100 * r['ci_level'])} % CI [{_f(ci[0])}, {_f(ci[1])}], "
            f"p = [{_f(r['p_lower'], 4)}, {_f(r['p_upper'], 4)}]; equivalence needs both p < "
            f"{_f(r['alpha'], 2)}): H2 {'accepted' if ok else 'rejected'}.</div>")


def _tests_table(res) -> str:
    h1, h2 = res["H1"], res["H2"]
    ci = h1.get("dz_ci95") or [None, None]
    return _table(["test", "statistic", "p", "effect / CI", "notes"], [
        ["H1 t-test LISC < NC", f"t({h1['df']}) = {_f(h1['t'])}", _f(h1["p"], 4),
         f"d_z = {_f(h1.get('dz'))} [{_f(ci[0])}, {_f(ci[1])}]",
         f"power {_f(h1.get('power'))}; n for 80 %: {h1.get('n_for_80_power')}"],
        ["robustness: Wilcoxon", f"W = {_f(h1['wilcoxon']['W'])}", _f(h1["wilcoxon"]["p"], 4),
         "", f"Shapiro–Wilk on differences p = {_f(h1['shapiro']['p'], 3)}"],
        ["H2 TOST FISC − LISC", f"t = {_f(h2['t_lower'])}, {_f(h2['t_upper'])}",
         f"{_f(h2['p_lower'], 4)}, {_f(h2['p_upper'], 4)}", f"mean diff {_f(h2['mean_diff'])}",
         ""]], left=1)


def build_report(*, store: st.Store, study_id: int | None = None) -> str:
    """The report as an HTML string."""
    res = analyze(store=store, study_id=study_id)
    sid = res["study"]["id"]
    data = collect(store=store, study_id=sid)
    study, subs = data["study"], data["subjects"]
    cfg, cs = study.config, study.controllers
    conds = list(cfg.conditions)
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>lisc report — "
             f"{html.escape(cfg.name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{html.escape(cfg.name)}: study report</h1>",
             f"<p>Generated {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')} by lisc from "
             f"study #{sid}. n = {res['n']} complete subjects of {res['n_enrolled']} enrolled."
             "</p>"]
    # Decisions first: what a reader wants.
    parts.append("<h2>Decisions</h2>")
    if res["H1"] is None:
        parts.append(f'<div class="dec no"><b>Not tested</b>: {html.escape(res["tests_note"])}.</div>')
    else:
        parts.append(_sentence_h1("RMSE", res["H1"], "the manipulator RMSE"))
        parts.append(_sentence_h2("RMSE", res["H2"], "the manipulator RMSE", "m"))
    for it in cfg.items:
        q = res["questionnaire"][it.id]
        if "H1" in q:
            parts.append(_sentence_h1(it.id, q["H1"], f"{it.id} ({html.escape(it.text)})"))
            parts.append(_sentence_h2(it.id, q["H2"], it.id, "points"))

    parts.append("<h2>Design</h2>")
    parts.append(f"<p>Controller set: <b>{cs.source}</b>; v = {study.params.v} m/s; "
                 f"L = {study.params.L} m, α_e = {study.params.alpha_e} rad, "
                 f"a_e = {study.params.a_e} m.</p>")
    parts.append(_table(["gain", "value"], [
        ["K_NC on [d_v, dθ]", _f(np.round(cs.K_NC, 3).tolist())],
        ["K_FI on x", _f(np.round(cs.K_FI, 3).tolist())],
        ["Ξ_a", _f(np.round(cs.Xi_a, 3).ravel().tolist())],
        ["Ξ_h", _f(np.round(cs.Xi_h, 3).tolist())],
        ["K_LI on [d_v, dθ, u_a, x_κ]", _f(np.round(cs.K_LI, 2).tolist())]]))

    parts.append("<h2>Protocol and counterbalancing</h2>")
    parts.append(f"<p>Within-subject; familiarisation {cfg.familiarisation_s:g} s, then per "
                 f"condition one run per trajectory type ({', '.join(cfg.trajectories)}, "
                 f"{cfg.run_s:g} s each) and the questionnaire. Condition order: Williams design "
                 f"(6 sequences), subject i gets sequence i mod 6. "
                 f"{html.escape(res['counterbalancing']['note'])}. Subjects saw only neutral "
                 "labels; the mapping below is the experimenter's.</p>")
    rows = []
    for code, s in sorted(subs.items(), key=lambda kv: kv[1]["idx"]):
        rows.append([html.escape(code), s["sequence_index"], " → ".join(s["order"]),
                     ", ".join(f"{c}: {html.escape(s['labels'][c])}" for c in conds),
                     "; ".join(f"{c}: {'/'.join(s['trajectories'][c])}" for c in conds),
                     "complete" if not s["missing"] else "missing " + ", ".join(s["missing"])])
    parts.append(_table(["subject", "seq.", "order", "labels", "trajectory order", "data"],
                        rows, left=6))
    if res["excluded"]:
        parts.append("<p><b>Excluded from the tests</b> (incomplete): " + ", ".join(
            f"{html.escape(e['subject'])} ({', '.join(e['missing'])})" for e in res["excluded"])
            + ".</p>")

    parts.append("<h2>Hypotheses and bounds</h2>")
    parts.append(f"<p>H1: LISC better than NC, one-tailed paired t-test, α = {cfg.alpha_h1:g} "
                 f"Bonferroni-corrected over {cfg.bonferroni} → {cfg.alpha_h1_corrected:g}. "
                 f"H2: FISC and LISC equivalent, paired TOST at α = {cfg.alpha_h2:g} "
                 f"({round(100 * (1 - 2 * cfg.alpha_h2))} % CI) with the declared bounds "
                 f"<b>RMSE [{cfg.tost_rmse[0]:g}, {cfg.tost_rmse[1]:g}] m</b> and "
                 f"<b>Q1–Q3 [{cfg.tost_items[0]:g}, {cfg.tost_items[1]:g}] points</b> on "
                 "FISC − LISC. Equivalence requires both one-sided p-values below α.</p>")

    parts.append("<h2>Manipulator RMSE</h2>")
    pub = dict(zip(("NC", "FISC", "LISC"), PUBLISHED.rmse))
    d = res["descriptives"]
    parts.append(_table(["", *conds], [
        ["mean (SD), m, ours", *[f"{_f(d[c]['mean'])} ({_f(d[c]['sd'])})" for c in conds]],
        ["paper, n = 16", *[f"{pub[c][0]:.3f} ({pub[c][1]:.3f})" for c in conds]]]))
    if res["H1"] is not None:
        parts.append(_tests_table(res))
    rm = {c: s["rmse"] for c, s in subs.items() if s["rmse_complete"]}
    figs = [svg(paired_figure(rm, conds, ylabel="RMSE of d_m / m",
                              title="RMSE per subject (lines pair a subject's conditions)"))]
    parts.append('<div class="figs">' + "".join(f"<div>{f}</div>" for f in figs) + "</div>")

    parts.append("<h2>Questionnaire</h2>")
    qrows = []
    qfigs = []
    for it in cfg.items:
        q = res["questionnaire"][it.id]
        pq = {"Q1": PUBLISHED.q1, "Q2": PUBLISHED.q2, "Q3": PUBLISHED.q3}.get(it.id)
        qrows.append([f"{it.id} {html.escape(it.text)} (0 {html.escape(it.low)} – 10 "
                      f"{html.escape(it.high)})",
                      *[f"{_f(q['descriptives'][c]['mean'], 2)} ({_f(q['descriptives'][c]['sd'], 2)})"
                        for c in conds],
                      (" / ".join(f"{m:.2f}" for m, _ in pq) if pq else "–"),
                      _f(q["H1"]["p"], 4) if "H1" in q else "–",
                      (f"{_f(q['H2']['p_lower'], 3)}, {_f(q['H2']['p_upper'], 3)}"
                       if "H2" in q else "–")])
        vals = {c: {k: s["answers"][k][it.id] for k in conds} for c, s in subs.items()
                if s["questionnaire_complete"]}
        if vals:
            qfigs.append(svg(paired_figure(vals, conds, ylabel="answer (0–10)", title=it.id)))
    parts.append(_table(["item", *[f"{c} mean (SD)" for c in conds], "paper means",
                         "H1 p", "H2 p (lower, upper)"], qrows))
    parts.append('<div class="figs">' + "".join(f"<div>{f}</div>" for f in qfigs) + "</div>")

    dq = res["data_quality"]
    parts.append("<h2>Data quality</h2>")
    counts = ", ".join(f"{html.escape(str(k))} {v}" for k, v in sorted(dq["by_status"].items()))
    parts.append(f"<p>{dq['attempts']} trial attempts ({counts}); only complete attempts "
                 f"enter the analysis (the latest of each subject, condition and track). A "
                 f"run with stale input in more than {dq['max_stale_fraction']:.1%} of its "
                 f"samples is invalid and was repeated. Over all attempts: "
                 f"{dq['stale_samples']} of {dq['samples']} samples had stale input, "
                 f"{_f(dq['paused_s'], 1)} s paused, {dq['missed_ticks']} missed ticks, "
                 f"{dq['dropped_inputs']} out-of-order input messages dropped.</p>")
    if dq["not_counted"]:
        parts.append(_table(["subject", "condition", "track", "attempt", "status", "reason",
                             "samples", "stale"],
                            [[html.escape(str(r[k] if r[k] is not None else "–"))
                              for k in ("subject", "condition", "trajectory", "attempt",
                                        "status", "reason", "samples", "stale_samples")]
                             for r in dq["not_counted"]]))

    parts.append("<h2>Example trajectories</h2>")
    first = next((c for c, s in sorted(subs.items(), key=lambda kv: kv[1]["idx"])
                  if s["rmse_complete"]), None)
    if first is not None:
        sub_id = next(s["id"] for s in st.list_subjects(store=store, study_id=sid)
                      if s["code"] == first)
        runs = [r for r in st.list_runs(store=store, subject_id=sub_id)
                if r["kind"] == "trial" and r["status"] == "complete"
                and r["trajectory"] == cfg.trajectories[0]]
        tfigs = []
        track = make_track(TrackConfig(kind=cfg.trajectories[0], duration=cfg.run_s,
                                       v=study.params.v))
        for c in conds:
            rr = [r for r in runs if r["condition"] == c]
            if not rr:
                continue
            r = max(rr, key=lambda r: r["attempt"])
            samples = st.get_samples(store=store, run_id=r["id"])
            if len(samples) == 0:
                continue
            tfigs.append(svg(run_figure(track, samples,
                                        title=f"{first}, {c}, {r['trajectory']} track, "
                                              f"RMSE {r['rmse']:.3f} m")))
        parts.append(f"<p>Subject {html.escape(first)}, the {cfg.trajectories[0]} track, one "
                     "run per condition.</p>")
        parts.append('<div class="figs">' + "".join(f"<div>{f}</div>" for f in tfigs) + "</div>")

    parts.append("<h2>Machine-readable results</h2><details><summary>JSON</summary><pre>"
                 + html.escape(json.dumps(res, indent=1)) + "</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts)
