"""Planning before the study: how many subjects each hypothesis needs (``lisc plan``), and a
preregistration draft. The inputs are effects stated in advance, from the paper's reported
statistics (``--from paper``, derivation in docs/planning.md) or from a pilot's data.

H1: the one-tailed paired t-test at the RMSE family's per-test α, power from the noncentral
t (:func:`study.analysis.statistics.n_for_power`; equal to statsmodels' ``TTestPower`` rounded up).
H2: the paired TOST at the H2 family's α for RMSE, power exact by numerical integration
over the sample SD (:func:`study.analysis.statistics.tost_power`, the bivariate noncentral t).
"""
from __future__ import annotations

import dataclasses
import datetime
import math

import numpy as np
import scipy.stats as ss

from controllers import PUBLISHED

from study.analysis import statistics as stt
from study.protocol.config import StudyConfig
from study.protocol.hypotheses import families_of

__all__ = ["PlanInputs", "Plan", "inputs_from_paper", "inputs_from_pilot", "plan",
           "prereg_markdown", "per_test_alpha"]


@dataclasses.dataclass(frozen=True)
class PlanInputs:
    """The effects a plan assumes (RMSE in m)."""

    source: str
    h1_dz: float          # d_z of NC − LISC (positive: LISC better)
    h1_mean_diff: float   # NC − LISC
    h1_sd_diff: float
    h2_mean_diff: float   # FISC − LISC, the true difference assumed
    h2_sd_diff: float
    derivation: str


@dataclasses.dataclass(frozen=True)
class Plan:
    inputs: PlanInputs
    power: float
    h1_alpha: float
    h1_n: int | None
    h2_alpha: float
    h2_bounds: tuple
    h2_n: int | None
    h2_method: str = ("exact: numerical integration over the sample SD's χ distribution "
                      "(the bivariate noncentral t)")

    def to_dict(self) -> dict:
        i = self.inputs
        return {"source": i.source,
                "H1": {"n": self.h1_n, "d_z": i.h1_dz, "mean_diff": i.h1_mean_diff,
                       "sd_diff": i.h1_sd_diff, "alpha": self.h1_alpha, "power": self.power,
                       "test": "one-tailed paired t-test (noncentral t)"},
                "H2": {"n": self.h2_n, "sd_diff": i.h2_sd_diff, "mean_diff": i.h2_mean_diff,
                       "bounds": list(self.h2_bounds), "alpha": self.h2_alpha,
                       "power": self.power, "test": "paired TOST", "method": self.h2_method},
                "derivation": i.derivation}


def inputs_from_paper() -> PlanInputs:
    """The effects implied by the paper's n = 16 results (RMSE means and SDs, p-values).

    H1: p = 7.1·10⁻³ one-tailed with 15 df gives t = t⁻¹(1 − p), d_z = t/√16; the mean
    difference NC − LISC = 0.502 − 0.349 m, so sd_diff = mean_diff/d_z.
    H2: p = [0.15, 0.43] with mean difference FISC − LISC = 0.327 − 0.349 = −0.022 m. With
    symmetric bounds ±Δ, t_lower = (d̄ + Δ)/se and t_upper = (d̄ − Δ)/se; a negative d̄ puts
    the smaller p on the upper test, so p_upper = 0.15, p_lower = 0.43, and adding the two
    equations gives se = 2·d̄/(t_lower + t_upper), sd_diff = se·√16, Δ = t_lower·se − d̄.
    """
    n = PUBLISHED.n_subjects
    (nc, _), (fisc, _), (lisc, _) = PUBLISHED.rmse
    t1 = float(ss.t.isf(PUBLISHED.p_H1, n - 1))
    dz = t1 / math.sqrt(n)
    md1 = nc - lisc
    p_upper, p_lower = min(PUBLISHED.p_H2), max(PUBLISHED.p_H2)
    t_lo = float(ss.t.isf(p_lower, n - 1))
    t_up = float(ss.t.ppf(p_upper, n - 1))
    md2 = fisc - lisc
    se = 2 * md2 / (t_lo + t_up)
    delta = t_lo * se - md2
    text = (f"H1: p = {PUBLISHED.p_H1:g} one-tailed, n = {n} → t({n - 1}) = {t1:.3f}, "
            f"d_z = t/√n = {dz:.3f}; NC − LISC = {nc} − {lisc} = {md1:.3f} m → SD of the "
            f"differences {md1 / dz:.3f} m. H2: p = {list(PUBLISHED.p_H2)}, FISC − LISC = "
            f"{fisc} − {lisc} = {md2:.3f} m; with symmetric bounds ±Δ the smaller p is the "
            f"upper test's (d̄ < 0): t_lower = {t_lo:.3f}, t_upper = {t_up:.3f} → se = "
            f"2·d̄/(t_lower + t_upper) = {se:.4f} m, SD of the differences {se * math.sqrt(n):.3f}"
            f" m, and the paper's bounds were about ±{delta:.3f} m (not stated in the paper).")
    return PlanInputs("paper", dz, md1, md1 / dz, md2, se * math.sqrt(n), text)


def inputs_from_pilot(*, store, study_id: int | None = None) -> PlanInputs:
    """The effects a pilot's complete subjects show (its RMSE per condition)."""
    from study.analysis.analyze import AnalysisError, analyze
    res = analyze(store=store, study_id=study_id)
    rm = res.rmse
    if res.n < 3:
        raise AnalysisError(f"the pilot has {res.n} complete subject(s): at least 3 needed")
    vals = list(res.data.rmse_complete().values())
    d1 = np.array([v["NC"] - v["LISC"] for v in vals])
    d2 = np.array([v["FISC"] - v["LISC"] for v in vals])
    sd1, sd2 = float(d1.std(ddof=1)), float(d2.std(ddof=1))
    text = (f"pilot study #{res.study['id']} {res.study['name']!r}, n = {rm.n} complete: "
            f"NC − LISC = {d1.mean():.4f} m (SD {sd1:.4f}), FISC − LISC = {d2.mean():.4f} m "
            f"(SD {sd2:.4f}).")
    return PlanInputs(f"pilot #{res.study['id']}", float(d1.mean() / sd1), float(d1.mean()),
                      sd1, float(d2.mean()), sd2, text)


def per_test_alpha(cfg: StudyConfig, hypothesis: str, outcome: str = "rmse") -> float:
    """The level one test is run at under its family's correction (Holm: its first, the
    strictest, step)."""
    for f in families_of(cfg):
        if f.hypothesis == hypothesis and outcome in f.outcomes:
            m = f.m if f.m is not None else len(f.outcomes)
            return f.alpha if f.correction == "none" else f.alpha / m
    raise ValueError(f"no family declares {hypothesis} on {outcome!r}")


def plan(cfg: StudyConfig, inputs: PlanInputs, *, power: float = 0.8) -> Plan:
    if not 0.5 <= power < 1:
        raise ValueError(f"expected 0.5 ≤ power < 1, got {power}")
    a1 = per_test_alpha(cfg, "H1")
    a2 = per_test_alpha(cfg, "H2")
    lo, hi = cfg.tost_rmse
    return Plan(inputs=inputs, power=power, h1_alpha=a1,
                h1_n=stt.n_for_power(inputs.h1_dz, a1, power), h2_alpha=a2, h2_bounds=(lo, hi),
                h2_n=stt.n_for_tost(sd_diff=inputs.h2_sd_diff, mean_diff=inputs.h2_mean_diff,
                                    low=lo, upp=hi, alpha=a2, power=power))


def _n_total(p: Plan) -> int | None:
    ns = [n for n in (p.h1_n, p.h2_n) if n is not None]
    if not ns:
        return None
    n = max(ns)
    return int(math.ceil(n / 6) * 6)   # whole Williams blocks of 6 sequences


def prereg_markdown(cfg: StudyConfig, p: Plan) -> str:
    """A preregistration draft from the config and the plan (to edit, then register)."""
    fams = families_of(cfg)
    i = p.inputs
    n = _n_total(p)
    lines = [
        f"# Preregistration draft: {cfg.name}",
        "",
        f"Written by `lisc plan` on {datetime.date.today().isoformat()} from the study "
        "config. Edit what does not describe your study before you register it.",
        "",
        "## Hypotheses",
        "- **H1**: with LISC the manipulator's tip follows its reference better than with NC "
        "(lower RMSE of d_m), and the questionnaire ratings are higher.",
        "- **H2**: FISC and LISC are equivalent: the difference FISC − LISC lies inside the "
        "declared bounds.",
        "",
        "## Design",
        f"Within-subject, three conditions ({', '.join(cfg.conditions)}; subjects see neutral "
        "labels only, drawn per subject), the condition order from a Williams design of 6 "
        f"sequences. Familiarisation {cfg.familiarisation_s:g} s, then per condition one run "
        f"of {cfg.run_s:g} s on each track ({', '.join(cfg.trajectories)}), then the "
        f"questionnaire ({', '.join(it.id for it in cfg.items)}, 0–10).",
        "",
        "## Outcomes",
        "- RMSE of the tip's lateral error d_m over a run (m), averaged over the tracks of a "
        "condition.",
        *[f"- {it.id}: {it.text} (0 = {it.low}, 10 = {it.high})" for it in cfg.items],
        "",
        "## Tests, α and families",
        "H1: one-tailed paired t-tests (LISC vs NC); beside each, Shapiro–Wilk on the "
        "differences and a Wilcoxon signed-rank test. H2: paired TOST (two one-sided tests) "
        "on FISC − LISC; equivalence only if both one-sided p are below α. Each test reports "
        "its mean difference and d_z with a CI at its own level.",
        "",
        "| family | hypothesis | outcomes | α (family-wise) | correction |",
        "|---|---|---|---|---|",
        *[f"| {f.name} | {f.hypothesis} | {', '.join(f.outcomes)} | {f.alpha:g} | "
          f"{f.correction}{'' if f.m is None else f' over m = {f.m}'} |" for f in fams],
        "",
        "## Equivalence bounds",
        f"RMSE [{cfg.tost_rmse[0]:g}, {cfg.tost_rmse[1]:g}] m; questionnaire "
        f"[{cfg.tost_items[0]:g}, {cfg.tost_items[1]:g}] points (FISC − LISC).",
        "",
        f"Justification: {cfg.bounds_justification}",
        "",
        "## Sample size",
        f"Planning inputs ({i.source}): {i.derivation}",
        "",
        f"- H1 (RMSE), one-tailed paired t-test at α = {p.h1_alpha:g}, d_z = {i.h1_dz:.3f}: "
        f"n = {p.h1_n} for power {p.power:g} (noncentral t).",
        f"- H2 (RMSE), paired TOST at α = {p.h2_alpha:g} within [{p.h2_bounds[0]:g}, "
        f"{p.h2_bounds[1]:g}] m, true difference {i.h2_mean_diff:.3f} m, SD of the "
        f"differences {i.h2_sd_diff:.3f} m: n = {p.h2_n} for power {p.power:g} "
        f"({p.h2_method}).",
        f"- Planned: **n = {n}** (the larger, rounded up to whole blocks of the 6 Williams "
        "sequences)." if n else "- No n: an effect is not in the tested direction.",
        "",
        "## Exclusions",
        f"- A trial run with stale input (older than 0.2 s) in more than "
        f"{cfg.max_stale_fraction:.1%} of its samples is invalid and repeated; only the "
        "latest complete attempt of each subject, condition and track counts.",
        "- Interrupted and aborted runs are repeated and do not count.",
        "- A subject without complete runs in every condition is left out of the RMSE tests; "
        "without every questionnaire, out of the questionnaire tests. The report lists every "
        "excluded subject with the reason.",
        "",
        "## Randomisation",
        f"Subjects fill slots in enrolment order; the 6 Williams sequences are allocated in "
        f"randomised permuted blocks of 6 slots (seed {cfg.seed}), a withdrawn subject's "
        "slot goes to the next enrolled subject, the course order within each condition is "
        "counterbalanced within each block, and the neutral labels are drawn per subject; "
        "all of it is recorded at enrolment, before the subject's first run.",
        "",
    ]
    return "\n".join(lines)
