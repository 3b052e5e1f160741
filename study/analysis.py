"""The analysis of a study database: which data count, the tables and the decisions."""
from __future__ import annotations

import json
import math

import numpy as np

from . import statistics as stt
from . import store as st
from .protocol import steps
from .service import load_study

__all__ = ["collect", "analyze", "AnalysisError", "data_quality"]


class AnalysisError(ValueError):
    """The database has no study, or too few complete subjects to test."""


def collect(*, store: st.Store, study_id: int) -> dict:
    """Per subject: RMSE per condition (mean of the latest complete run of each trajectory)
    and the answers per condition; which subjects are complete and why others are not."""
    study = load_study(store=store, study_id=study_id)
    cfg = study.config
    subjects = st.list_subjects(store=store, study_id=study_id)
    runs = st.list_runs(store=store, study_id=study_id)
    qs = st.list_questionnaires(store=store, study_id=study_id)
    by_subject = {}
    for s in subjects:
        sp = steps(s)
        latest = {}
        for r in runs:
            if r["subject_id"] != s["id"] or r["kind"] != "trial" or r["status"] != "complete":
                continue
            key = (r["condition"], r["trajectory"])
            if key not in latest or r["attempt"] > latest[key]["attempt"]:
                latest[key] = r
        rmse, missing = {}, []
        for c in cfg.conditions:
            vals = [latest[(c, t)]["rmse"] for t in cfg.trajectories if (c, t) in latest]
            if len(vals) == len(cfg.trajectories) and all(v is not None for v in vals):
                rmse[c] = float(np.mean(vals))
            else:
                missing.append(f"{c} runs")
        answers = {}
        for q in qs:
            if q["subject_id"] == s["id"]:
                answers[q["condition"]] = json.loads(q["answers_json"])
        missing_q = [c for c in cfg.conditions if c not in answers]
        by_subject[s["code"]] = {
            "idx": s["idx"], "sequence_index": s["sequence_index"],
            "order": json.loads(s["order_json"]), "labels": json.loads(s["labels_json"]),
            "trajectories": json.loads(s["trajectories_json"]), "rmse": rmse,
            "answers": answers, "rmse_complete": not missing,
            "questionnaire_complete": not missing_q,
            "missing": missing + [f"{c} questionnaire" for c in missing_q],
            "at_step": sp[s["step"]].kind, "runs": {f"{k[0]}/{k[1]}": v["rmse"]
                                                    for k, v in latest.items()},
        }
    return {"study": study, "subjects": by_subject}


def _pair(values: dict, a: str, b: str):
    codes = sorted(values)
    return (np.array([values[c][a] for c in codes]), np.array([values[c][b] for c in codes]))


def _tests(values: dict, *, better: str, alpha1: float, alpha2: float, bounds) -> dict:
    lisc, nc = _pair(values, "LISC", "NC")
    fisc, lisc2 = _pair(values, "FISC", "LISC")
    h1 = stt.paired_one_tailed(lisc, nc, alternative=better, alpha=alpha1)
    d_h1 = (nc - lisc) if better == "less" else (lisc - nc)  # positive: LISC better
    out_h1 = dict(h1)
    n = len(lisc)
    if n >= 3:
        es = stt.effect_size_dz(d_h1)
        out_h1.update(dz=es["dz"], dz_ci95=es["ci"],
                      power=stt.power_one_sided(es["dz"], n, alpha1),
                      n_for_80_power=stt.n_for_power(es["dz"], alpha1, 0.8),
                      shapiro=stt.normality(d_h1),
                      wilcoxon=stt.wilcoxon_one_tailed(lisc, nc, alternative=better))
    h2 = stt.tost_paired(fisc, lisc2, bounds[0], bounds[1], alpha=alpha2)
    if n >= 3:
        h2["dz"] = stt.effect_size_dz(fisc - lisc2)["dz"]
        h2["shapiro"] = stt.normality(fisc - lisc2)
    return {"H1": out_h1, "H2": h2}


def analyze(*, store: st.Store, study_id: int | None = None) -> dict:
    """All tables and decisions (the structure of ``lisc analyze --json``)."""
    studies = st.list_studies(store=store)
    if not studies:
        raise AnalysisError("the database holds no study")
    if study_id is None:
        study_id = studies[-1]["id"]
    data = collect(store=store, study_id=study_id)
    study, subs = data["study"], data["subjects"]
    cfg = study.config
    rmse_ok = {c: s["rmse"] for c, s in subs.items() if s["rmse_complete"]}
    q_ok = {c: s["answers"] for c, s in subs.items() if s["questionnaire_complete"]}
    excluded = [{"subject": c, "missing": s["missing"], "at_step": s["at_step"]}
                for c, s in subs.items() if s["missing"]]
    n = len(rmse_ok)
    if n == 0:
        raise AnalysisError(f"no complete subject yet ({len(subs)} enrolled; incomplete: "
                            f"{', '.join(e['subject'] for e in excluded) or 'none'})")
    desc = {c: stt.descriptives([v[c] for v in rmse_ok.values()]) for c in cfg.conditions}
    out = {
        "study": {"id": study_id, "name": cfg.name, "seed": cfg.seed,
                  "controllers": study.controllers.source, "v": study.params.v},
        "n": n, "n_enrolled": len(subs), "excluded": excluded,
        "counterbalancing": {
            "sequences": 6, "balanced": n % 6 == 0,
            "note": ("balanced: every Williams sequence used equally often" if n % 6 == 0 else
                     f"N = {n} is not a multiple of 6: the Williams sequences are used "
                     "unequally, so carry-over is not fully balanced")},
        "alpha_h1": cfg.alpha_h1, "bonferroni": cfg.bonferroni,
        "alpha_h1_corrected": cfg.alpha_h1_corrected, "alpha_h2": cfg.alpha_h2,
        "tost_bounds": {"rmse": list(cfg.tost_rmse), "items": list(cfg.tost_items)},
        "descriptives": desc,
        "data_quality": data_quality(store=store, study_id=study_id,
                                     max_stale_fraction=cfg.max_stale_fraction),
    }
    if n >= 3:
        out.update(_tests(rmse_ok, better="less", alpha1=cfg.alpha_h1_corrected,
                          alpha2=cfg.alpha_h2, bounds=cfg.tost_rmse))
    else:
        out.update(H1=None, H2=None)
    out["tests_note"] = None if n >= 3 else (
        f"n = {n} complete subject(s): the tests need at least 3; descriptives only")
    q = {}
    for it in cfg.items:
        vals = {c: {k: a[k][it.id] for k in cfg.conditions} for c, a in q_ok.items()}
        entry = {"n": len(vals), "text": it.text,
                 "descriptives": {k: stt.descriptives([v[k] for v in vals.values()])
                                  for k in cfg.conditions}}
        if len(vals) >= 3:
            entry.update(_tests(vals, better="greater", alpha1=cfg.alpha_h1_corrected,
                                alpha2=cfg.alpha_h2, bounds=cfg.tost_items))
        q[it.id] = entry
    out["questionnaire"] = q
    return _finite(out)


def data_quality(*, store: st.Store, study_id: int, max_stale_fraction: float) -> dict:
    """Trial attempts by status (only 'complete' ones enter the analysis), the attempts that
    do not count with their reasons, and the stale, paused and missed figures of all."""
    runs = [r for r in st.list_runs(store=store, study_id=study_id) if r["kind"] == "trial"]
    by = {}
    for r in runs:
        by[r["status"]] = by.get(r["status"], 0) + 1

    def total(key):
        return sum(r[key] or 0 for r in runs)
    return {
        "attempts": len(runs), "by_status": by,
        "not_counted": [{"subject": r["subject_code"], "condition": r["condition"],
                         "trajectory": r["trajectory"], "attempt": r["attempt"],
                         "status": r["status"], "reason": r["reason"],
                         "samples": r["n_samples"], "stale_samples": r["stale_samples"]}
                        for r in runs if r["status"] not in ("complete", "running")],
        "stale_samples": total("stale_samples"), "samples": total("n_samples"),
        "paused_s": round(total("paused_s"), 3), "missed_ticks": total("missed_ticks"),
        "dropped_inputs": total("dropped_inputs"), "max_stale_fraction": max_stale_fraction,
    }


def _finite(o):
    """NaN/inf → None so the JSON is standard."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
