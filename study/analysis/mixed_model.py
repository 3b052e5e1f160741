"""The report's secondary analysis: a linear mixed model of the run RMSE (statsmodels
``MixedLM``): ``rmse ~ condition + period + trajectory + (1 | subject)``, NC, period 1 and
the first trajectory as the references, REML. It uses every counted run (one per subject,
condition and trajectory), so period (carry-over, learning) and track effects are
estimated beside the condition's, which the paired tests average out.
"""
from __future__ import annotations

import dataclasses
import warnings

__all__ = ["MixedModelResult", "fit_mixed_model"]


@dataclasses.dataclass(frozen=True)
class MixedModelResult:
    formula: str
    n_obs: int
    n_groups: int
    terms: tuple          # (name, coef, se, z, p, ci_lo, ci_hi)
    group_var: float      # the subjects' random-intercept variance (m²)
    residual_var: float
    converged: bool
    warnings: tuple

    def to_dict(self) -> dict:
        return {"formula": self.formula, "n_obs": self.n_obs, "n_groups": self.n_groups,
                "terms": [dict(zip(("term", "coef", "se", "z", "p", "ci_lo", "ci_hi"), t))
                          for t in self.terms],
                "group_var": self.group_var, "residual_var": self.residual_var,
                "converged": self.converged, "warnings": list(self.warnings)}


def fit_mixed_model(runs, *, trajectories) -> MixedModelResult | None:
    """Fit on a table of counted runs with columns subject, condition, period, trajectory,
    rmse (a pandas DataFrame); None with fewer than 3 subjects."""
    import statsmodels.formula.api as smf
    df = runs.dropna(subset=["rmse"]).copy()
    if df["subject"].nunique() < 3:
        return None
    first = sorted(df["trajectory"].unique(), key=list(trajectories).index)[0]
    formula = (f"rmse ~ C(condition, Treatment('NC')) + C(period, Treatment(1)) + "
               f"C(trajectory, Treatment('{first}'))")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = smf.mixedlm(formula, df, groups=df["subject"])
        fit = model.fit(reml=True)
    ci = fit.conf_int()
    terms = []
    for name in fit.fe_params.index:
        terms.append((_pretty(name), float(fit.fe_params[name]), float(fit.bse_fe[name]),
                      float(fit.tvalues[name]), float(fit.pvalues[name]),
                      float(ci.loc[name, 0]), float(ci.loc[name, 1])))
    msgs = tuple(sorted({f"{w.category.__name__}: {w.message}" for w in caught}))
    return MixedModelResult(
        formula="rmse ~ condition + period + trajectory + (1 | subject)", n_obs=len(df),
        n_groups=int(df["subject"].nunique()), terms=tuple(terms),
        group_var=float(fit.cov_re.iloc[0, 0]), residual_var=float(fit.scale),
        converged=bool(fit.converged), warnings=msgs)


def _pretty(name: str) -> str:
    """``C(condition, Treatment('NC'))[T.LISC]`` → ``condition LISC (vs NC)``."""
    if name == "Intercept":
        return "intercept (NC, period 1, first track)"
    if "[T." in name:
        var = name.split("(")[1].split(",")[0]
        level = name.split("[T.")[1].rstrip("]")
        return f"{var} {level}"
    return name
