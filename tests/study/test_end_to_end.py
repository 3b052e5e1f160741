"""lisc pilot --db, then analyze / report / export, in the fast layer (no server process);
the report in Chromium is not blank (that one test is e2e)."""
import csv
import json

import numpy as np
import pytest

from app.cli import main
from tests.chromium import launch
from study import storage as st
from study.analysis.analyze import AnalysisError, analyze



@pytest.fixture(scope="module")
def pilot_db(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    cfg = d / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    text = cfg.read_text().replace("run_s = 100.0", "run_s = 20.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 5.0")
    cfg.write_text(text)
    db = d / "p.db"
    assert main(["pilot", "--subjects", "6", "--db", str(db), "--study", str(cfg), "--json"]) == 0
    return d, db


def test_analyze_json_shape(pilot_db, capsys):
    d, db = pilot_db
    assert main(["analyze", "--db", str(db), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n"] == 6 and res["counterbalancing"]["balanced"]
    assert set(res["descriptives"]) == {"NC", "FISC", "LISC"}
    assert {"t", "df", "p", "alpha", "supported", "decision", "ci", "effect"} <= set(res["H1"])
    assert {"low", "upp", "p_lower", "p_upper", "ci", "ci_level", "alpha", "equivalent",
            "decision"} <= set(res["H2"])
    assert res["H1"]["decision"] in ("supported", "not supported")
    assert res["H2"]["decision"] in ("equivalence shown", "equivalence not shown")
    assert res["H1"]["alpha"] == pytest.approx(0.01)          # 0.02 halved (the paper)
    assert res["H1"]["p_adjusted"] == pytest.approx(min(1, 2 * res["H1"]["p"]))
    assert "power" not in json.dumps(res)                      # no observed power
    for q in ("Q1", "Q2", "Q3"):
        assert {"H1", "H2"} <= set(res["questionnaire"][q])
    assert res["tost_bounds"] == {"rmse": [-0.1, 0.1], "items": [-1.0, 1.0]}
    fams = {f["name"]: f for f in res["families"]}
    assert set(fams) == {"H1 on RMSE", "H1 on the questionnaire", "H2 on each outcome"}
    assert fams["H1 on the questionnaire"]["correction"] == "holm"
    assert [t["outcome"] for t in fams["H2 on each outcome"]["tests"]] == ["rmse", "Q1", "Q2", "Q3"]


def test_export_files(pilot_db, tmp_path):
    d, db = pilot_db
    out = tmp_path / "x"
    assert main(["export", "--db", str(db), "--out", str(out)]) == 0
    runs = list(csv.DictReader((out / "runs.csv").open()))
    assert {"subject", "condition", "label", "period", "position", "trajectory", "status",
            "rmse", "stale_fraction", "counted"} <= set(runs[0])
    trials = [r for r in runs if r["kind"] == "trial"]
    assert len(trials) == 36 and {r["condition"] for r in trials} == {"NC", "FISC", "LISC"}
    fam = [r for r in runs if r["kind"] == "familiarisation"]
    assert {r["condition"] for r in fam} == {"practice"} and {r["label"] for r in fam} == {"Practice"}
    assert {r["controller"] for r in fam} == {"NC"}
    subjects = list(csv.DictReader((out / "subjects.csv").open()))
    assert len(subjects) == 6 and all(s["label_NC"].startswith("Controller") for s in subjects)
    assert all(s["virtual"] == "True" for s in subjects)
    n_samples = sum(1 for _ in (out / "samples.csv").open()) - 1
    assert n_samples == 6 * (6 * 500 + 125)
    assert (out / "results.csv").read_text().count("H1.p") >= 1


def test_export_bundle_redoes_the_analysis(pilot_db, tmp_path):
    """The bundle alone: every file in the manifest with its hash, every column in the
    codebook, ISO timestamps, no JSON in a cell, and H1/H2 recomputed from runs.csv."""
    import hashlib

    import pandas as pd
    import scipy.stats as ss
    d, db = pilot_db
    out = tmp_path / "bundle"
    assert main(["export", "--db", str(db), "--out", str(out)]) == 0
    manifest = dict(reversed(line.split("  ")) for line in
                    (out / "manifest.sha256").read_text().splitlines())
    files = {p.name for p in out.iterdir()} - {"manifest.sha256"}
    assert set(manifest) == files
    for name, h in manifest.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == h, name
    assert {"README.md", "codebook.csv", "subjects.csv", "runs.csv", "questionnaires.csv",
            "samples.csv", "events.csv", "results.csv", "study.json", "design.json",
            "study.toml"} <= files
    book = pd.read_csv(out / "codebook.csv")
    for name in ("subjects.csv", "runs.csv", "questionnaires.csv", "samples.csv",
                 "events.csv", "results.csv"):
        cols = set(pd.read_csv(out / name, nrows=5).columns)
        assert cols <= set(book[book.table == name].column), (name, cols - set(book.column))
    runs = pd.read_csv(out / "runs.csv")
    assert pd.to_datetime(runs.started_at).dt.tz is not None      # ISO 8601, UTC
    for name in ("subjects.csv", "runs.csv", "questionnaires.csv", "events.csv"):
        text = (out / name).read_text()
        assert "{" not in text and "[" not in text, name                 # no JSON in cells
    q = pd.read_csv(out / "questionnaires.csv")
    assert len(q) == 6 * 3 * 3 and set(q.item) == {"Q1", "Q2", "Q3"}
    # H1 and H2 from runs.csv alone
    cfg = json.loads((out / "study.json").read_text())
    per = runs[runs.counted].groupby(["subject", "condition"]).rmse.mean().unstack()
    t = ss.ttest_rel(per.LISC, per.NC, alternative="less")
    store = st.open_store(str(db))
    res = analyze(store=store)
    store.close()
    assert t.pvalue == pytest.approx(res.H1.p, abs=1e-12)
    dd = per.FISC - per.LISC
    lo, hi = cfg["tost_rmse"]
    p_lo = ss.ttest_1samp(dd, lo, alternative="greater").pvalue
    p_hi = ss.ttest_1samp(dd, hi, alternative="less").pvalue
    assert (p_lo, p_hi) == pytest.approx((res.H2.p_lower, res.H2.p_upper), abs=1e-12)
    ev = pd.read_csv(out / "events.csv")
    assert {"consented", "virtual_subject"} <= set(ev.kind)


@pytest.mark.e2e   # a real browser
def test_report_opens_in_chromium(pilot_db, tmp_path):
    from playwright.sync_api import sync_playwright
    d, db = pilot_db
    out = tmp_path / "report.html"
    assert main(["report", "--db", str(db), "--out", str(out)]) == 0
    html = out.read_text()
    assert "<svg" in html
    # self-contained: nothing is loaded from elsewhere (namespace URIs are not loads)
    for needle in ('src="http', "src='http", 'href="http', "<link", "url(http", "<script src"):
        assert needle not in html
    png = tmp_path / "report.png"
    with sync_playwright() as p:
        b = launch(p)
        page = b.new_page(viewport={"width": 1200, "height": 1600})
        page.goto(out.as_uri())
        assert "H1 (RMSE)" in page.inner_text("body")
        page.screenshot(path=str(png), full_page=True)
        b.close()
    from PIL import Image
    img = np.asarray(Image.open(png).convert("L"), dtype=float)
    assert img.std() > 10  # not blank
    assert img.shape[0] > 3000  # the whole report, figures included


def test_report_sections(pilot_db, tmp_path):
    """Methods, subject flow, assumption checks, the mixed model, data quality per run,
    provenance (versions, commit, the database's SHA-256) and the synthetic banner."""
    import hashlib
    import re

    import pandas as pd
    import statsmodels.formula.api as smf
    from playwright.sync_api import sync_playwright
    d, db = pilot_db
    out = tmp_path / "report.html"
    assert main(["report", "--db", str(db), "--out", str(out)]) == 0
    html = out.read_text()
    for sec in ('id="methods"', 'id="flow"', 'id="assumptions"', 'id="mixed"',
                'id="quality"', 'id="provenance"'):
        assert sec in html, sec
    assert "Williams design" in html and "Families: H1 on RMSE" in html
    assert hashlib.sha256(db.read_bytes()).hexdigest() in html
    assert re.search(r"<td[^>]*>statsmodels</td><td[^>]*>\d", html)
    # the mixed model's LISC coefficient, refitted independently from the export
    bundle = tmp_path / "x"
    assert main(["export", "--db", str(db), "--out", str(bundle)]) == 0
    runs = pd.read_csv(bundle / "runs.csv")
    runs = runs[runs.counted]
    fit = smf.mixedlm("rmse ~ C(condition, Treatment('NC')) + C(period) + C(trajectory)",
                      runs, groups=runs["subject"]).fit(reml=True)
    coef = fit.fe_params["C(condition, Treatment('NC'))[T.LISC]"]
    m = re.search(r"condition LISC</td><td[^>]*>(-?[0-9.e-]+)</td>", html)
    assert m and float(m.group(1)) == pytest.approx(coef, abs=6e-5)
    # per-run data quality: one row per trial attempt, lateness p99 in ms
    assert html.count(">Controller ") >= 36 and "lateness p99 (ms)" in html
    with sync_playwright() as p:
        b = launch(p)
        page = b.new_page(viewport={"width": 1100, "height": 900})
        page.goto(out.as_uri())
        banner = page.locator("#synthetic")
        assert banner.inner_text() == "synthetic subjects (lisc pilot): not evidence about people"
        # fixed at the top: on screen while scrolling and on every printed page
        assert page.evaluate("getComputedStyle(document.getElementById('synthetic')).position") == "fixed"
        page.evaluate("window.scrollTo(0, document.body.scrollHeight / 2)")
        box = banner.bounding_box()
        assert box["y"] == 0 and box["height"] > 20
        b.close()


def test_partial_data_is_analysed_on_complete_subjects(pilot_db):
    d, db = pilot_db
    store = st.open_store(str(db))
    from study.protocol.service import enrol, load_study
    study = load_study(store=store, study_id=1)
    enrol(store=store, study=study, code="LATE")
    res = analyze(store=store)
    assert res.n == 6 and res.n_enrolled == 7
    assert res.excluded[0].subject == "LATE"
    store.close()


def test_bad_inputs(tmp_path, capsys):
    assert main(["analyze", "--db", str(tmp_path / "missing.db")]) == 2
    assert "no such database" in capsys.readouterr().err
    store = st.open_store(str(tmp_path / "empty.db"))
    store.close()
    assert main(["analyze", "--db", str(tmp_path / "empty.db")]) == 2
    assert "no study" in capsys.readouterr().err
    with pytest.raises(AnalysisError):
        analyze(store=st.open_store(str(tmp_path / "empty.db")))


@pytest.mark.parametrize("a1,a2", [(0.01, 0.01), (0.05, 0.05), (0.10, 0.10), (0.02, 0.10)])
def test_whole_pipeline_at_other_alphas(tmp_path, capsys, a1, a2):
    """Any α works end to end (α_H2 ≠ 0.05 once renamed the CI key and crashed analyze and
    report): the levels, the CI levels and the decisions follow the config."""
    cfg = tmp_path / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    text = cfg.read_text().replace("run_s = 100.0", "run_s = 10.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 2.0").replace(
        "alpha_h1 = 0.02", f"alpha_h1 = {a1}").replace("alpha_h2 = 0.05", f"alpha_h2 = {a2}")
    cfg.write_text(text)
    db = tmp_path / "p.db"
    assert main(["pilot", "--subjects", "4", "--db", str(db), "--study", str(cfg)]) == 0
    capsys.readouterr()
    assert main(["analyze", "--db", str(db)]) == 0
    text_out = capsys.readouterr().out
    assert "H2 FISC ≡ LISC" in text_out and f"{100 * (1 - 2 * a2):g} % CI" in text_out
    assert main(["analyze", "--db", str(db), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    h1, h2 = res["H1"], res["H2"]
    assert h1["alpha"] == pytest.approx(a1 / 2) and h1["family_alpha"] == pytest.approx(a1)
    assert h1["ci"]["level"] == pytest.approx(1 - a1 / 2)
    assert h1["supported"] == (h1["p"] < a1 / 2)
    assert h2["alpha"] == pytest.approx(a2) and h2["ci_level"] == pytest.approx(1 - 2 * a2)
    assert h2["equivalent"] == (h2["p_lower"] < a2 and h2["p_upper"] < a2)
    for q in ("Q1", "Q2", "Q3"):
        t = res["questionnaire"][q]["H2"]
        assert t["ci"]["level"] == pytest.approx(1 - 2 * a2)
    out = tmp_path / "r.html"
    assert main(["report", "--db", str(db), "--out", str(out)]) == 0
    html = out.read_text()
    assert f"{round(100 * (1 - 2 * a2), 1):g} % CI" in html and "H1 on RMSE" in html
    assert "accepted" not in html and "rejected" not in html


def test_declared_families_and_their_corrections(tmp_path, capsys):
    """A config's own families: Holm across RMSE and Q1 for H1, Bonferroni over the TOSTs;
    the adjusted p and the decisions follow statsmodels' multipletests."""
    from statsmodels.stats.multitest import multipletests
    cfg = tmp_path / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    text = cfg.read_text().replace("run_s = 100.0", "run_s = 10.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 2.0").replace(
        "[hypotheses]", """[hypotheses]
[[hypotheses.families]]
name = "H1 main"
hypothesis = "H1"
outcomes = ["rmse", "Q1"]
alpha = 0.05
correction = "holm"
[[hypotheses.families]]
name = "H2 all"
hypothesis = "H2"
outcomes = ["rmse", "Q1", "Q2", "Q3"]
alpha = 0.05
correction = "bonferroni"
""", 1)
    # the [[families]] tables must follow the [hypotheses] keys: move those keys up
    head, rest = text.split("[[hypotheses.families]]", 1)
    keys = "\n".join(line for line in rest.split("[[items]]")[0].splitlines()
                     if line.split("=")[0].strip() in ("alpha_h1", "bonferroni", "alpha_h2",
                                                       "tost_rmse", "tost_items"))
    rest = "\n".join(line for line in rest.splitlines()
                     if line.split("=")[0].strip() not in ("alpha_h1", "bonferroni",
                                                           "alpha_h2", "tost_rmse",
                                                           "tost_items"))
    cfg.write_text(head + keys + "\n[[hypotheses.families]]" + rest)
    db = tmp_path / "p.db"
    assert main(["pilot", "--subjects", "4", "--db", str(db), "--study", str(cfg)]) == 0
    capsys.readouterr()
    store = st.open_store(str(db))
    res = analyze(store=store)
    store.close()
    h1 = [res.H1, res.questionnaire["Q1"].H1]
    assert [t.family for t in h1] == ["H1 main", "H1 main"]
    assert res.questionnaire["Q2"].H1 is None          # in no H1 family: not tested
    ref = multipletests([t.p for t in h1], alpha=0.05, method="holm")
    assert [t.p_adjusted for t in h1] == pytest.approx(list(ref[1]), abs=1e-12)
    assert [t.supported for t in h1] == list(ref[0])
    h2 = [res.H2] + [res.questionnaire[q].H2 for q in ("Q1", "Q2", "Q3")]
    assert all(t.alpha == pytest.approx(0.05 / 4) for t in h2)
    assert all(t.ci.level == pytest.approx(1 - 2 * 0.05 / 4) for t in h2)
    d = res.to_dict()
    assert [f["name"] for f in d["families"]] == ["H1 main", "H2 all"]
