"""The study's hypotheses: its test families (which tests share an error rate, at which α,
with which correction) and why its equivalence bounds are what they are."""
from __future__ import annotations

import dataclasses

from study.protocol.fields import ConfigError, bounds, number

__all__ = ["TestFamily", "DEFAULT_BOUNDS_JUSTIFICATION", "families_of", "parse_families",
           "parse_justification"]


@dataclasses.dataclass(frozen=True)
class TestFamily:
    """Tests whose error rate is controlled together: ``alpha`` family-wise, by
    ``correction`` ("bonferroni", "holm" or "none") over ``m`` tests (default: the
    family's own; more when its α also covers tests outside it)."""

    name: str
    hypothesis: str          # "H1" (LISC better than NC) or "H2" (FISC ≡ LISC)
    outcomes: tuple          # "rmse" and questionnaire item ids
    alpha: float
    correction: str = "bonferroni"
    m: int | None = None


#: Why the default equivalence bounds are what they are (the report and the
#: preregistration print it; a config that sets its own bounds must give its own).
DEFAULT_BOUNDS_JUSTIFICATION = (
    "lisc's defaults. RMSE ±0.1 m: about a third of the paper's FISC and LISC RMSE "
    "(0.327 and 0.349 m), well inside the tip's working width; a smaller difference would "
    "not change which support a driver could use. Questionnaire ±1 point on the 0–10 "
    "scales: one scale step, the resolution of the answers.")


def parse_justification(h, default_rmse: tuple, default_items: tuple) -> str:
    """``hypotheses.bounds_justification``: required when the bounds are not the defaults."""
    if "bounds_justification" not in h:
        if (bounds(h, "tost_rmse", default_rmse) != default_rmse
                or bounds(h, "tost_items", default_items) != default_items):
            raise ConfigError("hypotheses.bounds_justification: required with your own "
                              "tost_rmse/tost_items: say why a difference inside the bounds "
                              "does not matter (the report and the preregistration print it)")
        return DEFAULT_BOUNDS_JUSTIFICATION
    val = h["bounds_justification"]
    if not isinstance(val, str) or len(val.strip()) < 20:
        raise ConfigError("hypotheses.bounds_justification: expected a sentence or more "
                          "(at least 20 characters)")
    return val.strip()


def parse_families(h, items) -> tuple | None:
    """``hypotheses.families``: the study's own test families (None: the paper's)."""
    raw = h.get("families")
    if raw is None:
        return None
    if not isinstance(raw, list) or not raw:
        raise ConfigError("hypotheses.families: expected a list of tables")
    outcomes = {"rmse", *(i.id for i in items)}
    seen, out = set(), []
    for i, f in enumerate(raw):
        where = f"hypotheses.families[{i}]"
        if not isinstance(f, dict):
            raise ConfigError(f"{where}: expected a table")
        unknown = set(f) - {"name", "hypothesis", "outcomes", "alpha", "correction", "m"}
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
        name = f.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"{where}.name: expected a non-empty string")
        hyp = f.get("hypothesis")
        if hyp not in ("H1", "H2"):
            raise ConfigError(f"{where}.hypothesis: expected 'H1' or 'H2', got {hyp!r}")
        outs = f.get("outcomes")
        if (not isinstance(outs, list) or not outs
                or any(o not in outcomes for o in outs) or len(set(outs)) != len(outs)):
            raise ConfigError(f"{where}.outcomes: expected distinct names from "
                              f"{sorted(outcomes)}, got {outs!r}")
        for o in outs:
            if (hyp, o) in seen:
                raise ConfigError(f"{where}: {hyp} on {o!r} is already in another family")
            seen.add((hyp, o))
        alpha = number(f, "alpha", None, prob=True)
        corr = f.get("correction", "bonferroni")
        if corr not in ("bonferroni", "holm", "none"):
            raise ConfigError(f"{where}.correction: expected 'bonferroni', 'holm' or "
                              f"'none', got {corr!r}")
        m = f.get("m")
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < len(outs)):
            raise ConfigError(f"{where}.m: expected an integer ≥ the family's "
                              f"{len(outs)} tests, got {m!r}")
        out.append(TestFamily(name.strip(), hyp, tuple(outs), alpha, corr, m))
    return tuple(out)


def families_of(cfg) -> tuple:
    """The study's test families: its own, else the paper's. H1 on RMSE at α_H1 with
    Bonferroni over ``bonferroni`` tests (the paper: 0.02 halved, because the data also
    serve H2); H1 on the questionnaire items at the same corrected α, Holm across the
    items; H2 on each outcome at α_H2 (each TOST its own claim)."""
    if cfg.families is not None:
        return cfg.families
    ids = tuple(i.id for i in cfg.items)
    return (TestFamily("H1 on RMSE", "H1", ("rmse",), cfg.alpha_h1, "bonferroni",
                       cfg.bonferroni),
            TestFamily("H1 on the questionnaire", "H1", ids, cfg.alpha_h1_corrected, "holm"),
            TestFamily("H2 on each outcome", "H2", ("rmse", *ids), cfg.alpha_h2, "none"))
