"""`lisc plan`: subjects needed for H1 and H2 from stated effects, and the preregistration
draft (issue 14 §3). H1's n is checked against statsmodels; H2's exact power against a
simulation in tests/study/test_statistics.py."""
import json
import math

import numpy as np
import pytest
from statsmodels.stats.power import TTestPower

from app.cli import main
from study.analysis import statistics as stt
from study.protocol.config import StudyConfig, parse_config
from study.protocol.fields import ConfigError
from study.analysis.planning import inputs_from_paper, inputs_from_pilot, plan


def test_effects_implied_by_the_paper():
    i = inputs_from_paper()
    # the figures: d_z ≈ 0.69, SD of the differences ≈ 0.22 m (tolerance 0.005)
    assert i.h1_dz == pytest.approx(0.69, abs=0.005)
    assert i.h1_sd_diff == pytest.approx(0.22, abs=0.005)
    assert i.h2_mean_diff == pytest.approx(-0.022, abs=1e-12)
    # the derivation reproduces the paper's p-values from the implied numbers
    import scipy.stats as ss
    se = i.h2_sd_diff / 4
    t_up = ss.t.ppf(0.15, 15)
    delta = i.h2_mean_diff - t_up * se
    assert ss.t.sf((i.h2_mean_diff + delta) / se, 15) == pytest.approx(0.43, abs=1e-9)
    assert ss.t.sf(i.h1_dz * 4, 15) == pytest.approx(7.1e-3, abs=1e-12)


@pytest.mark.parametrize("power", [0.8, 0.9])
def test_plan_n_against_statsmodels_and_the_exact_tost_power(power):
    cfg = StudyConfig()
    p = plan(cfg, inputs_from_paper(), power=power)
    assert p.h1_alpha == pytest.approx(0.01)     # 0.02 halved
    ref = TTestPower().solve_power(effect_size=p.inputs.h1_dz, alpha=p.h1_alpha, power=power,
                                   alternative="larger")
    assert p.h1_n == math.ceil(ref)
    kw = dict(sd_diff=p.inputs.h2_sd_diff, mean_diff=p.inputs.h2_mean_diff, low=-0.1,
              upp=0.1, alpha=0.05)
    assert stt.tost_power(p.h2_n, **kw) >= power > stt.tost_power(p.h2_n - 1, **kw)


def test_plan_cli_json_and_prereg(tmp_path, capsys):
    study = tmp_path / "s.toml"
    study.write_text('[hypotheses]\ntost_rmse = [-0.05, 0.05]\nbounds_justification = '
                     '"Five centimetres is the mower head\'s overlap with the verge."\n')
    pre = tmp_path / "prereg.md"
    assert main(["plan", "--study", str(study), "--from", "paper", "--json",
                 "--prereg", str(pre)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d["H1"]) >= {"n", "d_z", "alpha", "power"}
    assert set(d["H2"]) >= {"n", "sd_diff", "mean_diff", "bounds", "alpha", "power"}
    assert d["H2"]["bounds"] == [-0.05, 0.05]
    # narrower bounds need more subjects than the default ±0.1 m
    assert d["H2"]["n"] > plan(StudyConfig(), inputs_from_paper()).h2_n
    text = pre.read_text()
    for section in ("## Hypotheses", "## Outcomes", "## Tests, α and families",
                    "## Equivalence bounds", "## Sample size", "## Exclusions",
                    "## Randomisation"):
        assert section in text
    assert "mower head's overlap" in text and f"n = {d['H2']['n']}" in text
    assert "2.0%" in text and "| H1 on the questionnaire | H1 | Q1, Q2, Q3 | 0.01 | holm |" in text


def test_plan_from_a_pilot(tmp_path, capsys):
    cfg = tmp_path / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    cfg.write_text(cfg.read_text().replace("run_s = 100.0", "run_s = 10.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 2.0"))
    db = tmp_path / "pilot.db"
    assert main(["pilot", "--subjects", "4", "--db", str(db), "--study", str(cfg)]) == 0
    capsys.readouterr()
    assert main(["plan", "--from", str(db), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    from study import storage as st
    from study.analysis.analyze import collect
    store = st.open_store(str(db))
    subs = collect(store=store, study_id=1).subjects
    dd = np.array([s.rmse["NC"] - s.rmse["LISC"] for s in subs.values()])
    assert d["H1"]["d_z"] == pytest.approx(dd.mean() / dd.std(ddof=1), rel=1e-12)
    assert inputs_from_pilot(store=store).source == "pilot #1"
    store.close()


def test_plan_errors_and_the_justification_rule(tmp_path, capsys):
    assert main(["plan", "--power", "1.2"]) == 2
    assert "lisc: error: --power: expected 0.5 ≤ power < 1" in capsys.readouterr().err
    assert main(["plan", "--from", str(tmp_path / "none.db")]) == 2
    assert "--from: expected 'paper' or a pilot database" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="bounds_justification: required"):
        parse_config({"hypotheses": {"tost_rmse": [-0.2, 0.2]}})
    with pytest.raises(ConfigError, match="at least 20 characters"):
        parse_config({"hypotheses": {"tost_rmse": [-0.2, 0.2], "bounds_justification": "ok"}})
