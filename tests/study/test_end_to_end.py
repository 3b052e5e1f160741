"""lisc pilot --db, then analyze / report / export; the report in Chromium is not blank."""
import csv
import json

import numpy as np
import pytest

from app.cli import main
from study import store as st
from study.analysis import AnalysisError, analyze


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
    assert {"t", "df", "p", "alpha", "accepted"} <= set(res["H1"])
    assert {"low", "upp", "p_lower", "p_upper", "ci90", "alpha", "equivalent"} <= set(res["H2"])
    assert res["H1"]["alpha"] == pytest.approx(0.01)
    for q in ("Q1", "Q2", "Q3"):
        assert {"H1", "H2"} <= set(res["questionnaire"][q])
    assert res["tost_bounds"] == {"rmse": [-0.1, 0.1], "items": [-1.0, 1.0]}


def test_export_files(pilot_db, tmp_path):
    d, db = pilot_db
    out = tmp_path / "x"
    assert main(["export", "--db", str(db), "--out", str(out)]) == 0
    runs = list(csv.DictReader((out / "runs.csv").open()))
    assert {"subject", "condition", "trajectory", "status", "rmse"} <= set(runs[0])
    trials = [r for r in runs if r["kind"] == "trial"]
    assert len(trials) == 36 and {r["condition"] for r in trials} == {"NC", "FISC", "LISC"}
    subjects = list(csv.DictReader((out / "subjects.csv").open()))
    assert len(subjects) == 6 and all("Controller" in s["labels"] for s in subjects)
    n_samples = sum(1 for _ in (out / "samples.csv").open()) - 1
    assert n_samples == 6 * (6 * 500 + 125)
    assert (out / "results.csv").read_text().count("H1.p") >= 1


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
        b = p.chromium.launch(executable_path="/usr/bin/chromium",
                              args=["--no-sandbox", "--disable-gpu",
                                    "--disable-background-networking"])
        page = b.new_page(viewport={"width": 1200, "height": 1600})
        page.goto(out.as_uri())
        assert "H1 (RMSE)" in page.inner_text("body")
        page.screenshot(path=str(png), full_page=True)
        b.close()
    from PIL import Image
    img = np.asarray(Image.open(png).convert("L"), dtype=float)
    assert img.std() > 10  # not blank
    assert img.shape[0] > 3000  # the whole report, figures included


def test_partial_data_is_analysed_on_complete_subjects(pilot_db):
    d, db = pilot_db
    store = st.open_store(str(db))
    from study.service import enrol, load_study
    study = load_study(store=store, study_id=1)
    enrol(store=store, study=study, code="LATE")
    res = analyze(store=store)
    assert res["n"] == 6 and res["n_enrolled"] == 7
    assert res["excluded"][0]["subject"] == "LATE"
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
