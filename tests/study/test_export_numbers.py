"""The experimenter's numbers, read back from the files (issue 26 §6): practice is labelled
practice, samples carry their run's kind, ids are whole numbers, no raw nan anywhere, the
exclusion of a withdrawn subject reads as one; and every text cell is neutralised whatever
pandas' dtype for text (issue 22 §6, the part of it in this writer)."""
import csv

import pandas as pd
import pytest

from app.cli import main
from study import storage as st
from study.protocol.service import load_study
from study.simulation.pilot import run_pilot_db


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """3 virtual subjects through the real protocol (5 s runs), one of them withdrawn."""
    d = tmp_path_factory.mktemp("numbers")
    cfg = d / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    cfg.write_text(cfg.read_text().replace("run_s = 100.0", "run_s = 5.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 2.0"))
    db = d / "s.db"
    assert main(["pilot", "--subjects", "3", "--db", str(db), "--study", str(cfg)]) == 0
    store = st.open_store(str(db))
    study = load_study(store=store, study_id=st.list_studies(store=store)[-1].id)
    run_pilot_db(store=store, study=study, n_subjects=1, seed=9)   # a 4th, then withdrawn
    s = st.list_subjects(store=store, study_id=study.id)[-1]
    st.withdraw_subject(store=store, subject_id=s.id, reason="=felt unwell")
    store.close()
    out = d / "bundle"
    assert main(["export", "--db", str(db), "--out", str(out)]) == 0
    return db, out


def test_practice_is_practice_and_samples_carry_the_kind(small_study):
    _, out = small_study
    runs = pd.read_csv(out / "runs.csv")
    fam = runs[runs.kind == "familiarisation"]
    assert set(fam.condition) == {"practice"} and set(fam.controller) == {"NC"}
    assert set(fam.label) == {"Practice"}
    trial = runs[runs.kind == "trial"]
    assert set(trial.condition) == {"NC", "FISC", "LISC"}
    assert (trial.condition == trial.controller).all()
    samples = pd.read_csv(out / "samples.csv")
    assert set(samples.kind) == {"familiarisation", "trial"}
    # condition == "NC" selects NC's trial samples only, not the practice's
    nc = samples[samples.condition == "NC"]
    assert set(nc.kind) == {"trial"}
    assert set(nc.run_id) == set(trial[trial.condition == "NC"].run_id)
    assert len(samples[samples.kind == "familiarisation"]) == int(fam.n_samples.sum())


def test_ids_are_whole_numbers(small_study):
    _, out = small_study
    with (out / "events.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    run_ids = [r["run_id"] for r in rows if r["run_id"]]
    assert run_ids and all(v.isdigit() for v in run_ids), run_ids[:5]
    assert all(r["event_id"].isdigit() for r in rows)
    steps = [r["detail_step"] for r in rows if r.get("detail_step")]
    assert steps and all(v.lstrip("-").isdigit() for v in steps), steps[:5]


def test_no_raw_nan_in_the_report_or_analyze(small_study, tmp_path, capsys):
    db, _ = small_study
    assert main(["analyze", "--db", str(db)]) == 0
    text = capsys.readouterr().out
    assert "nan" not in text.lower().replace("nancy", "")
    assert "withdrawn at the " in text and "felt unwell" in text
    assert "missing withdrawn" not in text
    assert main(["report", "--db", str(db), "--out", str(tmp_path / "r.html")]) == 0
    html = (tmp_path / "r.html").read_text()
    assert ">nan<" not in html and "(nan)" not in html and " nan " not in html
    assert "missing withdrawn" not in html
    # which objective made K_LI, and which cohort model the synthetic subjects came from
    # (issue 21 §5): this pilot ran the published set
    assert "how K_LI was made" in html and "printed K_LI, lagged integrator" in html
    assert "LISC held out of every fit" in html


def test_every_text_cell_is_neutralised_whatever_its_dtype(small_study):
    """The withdrawal reason starts with '=': in events.csv it must be written as '=… (text),
    through pandas' str dtype (pandas 3), not as a live formula."""
    _, out = small_study
    with (out / "events.csv").open(newline="") as f:
        cells = [v for r in csv.reader(f) for v in r]
    assert any("felt unwell" in v for v in cells)
    assert not [v for v in cells if v.startswith(("=", "+", "@"))], \
        [v for v in cells if v.startswith(("=", "+", "@"))][:5]


def test_the_report_reports_the_analysis_it_is_given(small_study, monkeypatch):
    """The report is made from one :class:`Analysis` (issue 25 §1): given one, it neither
    analyses nor collects the study again, and its numbers are that analysis's."""
    import study.analysis.analyze as an
    import study.outputs.report as rp
    db, _ = small_study
    store = st.open_store(str(db))
    try:
        res = an.analyze(store=store)
        assert res.data is not None and len(res.data.subjects) == 4
        withdrawn = [s for s in res.data.subjects.values() if s.withdrawn]
        assert len(withdrawn) == 1 and not withdrawn[0].rmse_complete
        assert [e.subject for e in res.excluded] == [withdrawn[0].code]

        def again(**_):
            raise AssertionError("the report analysed or collected the study again")
        monkeypatch.setattr(an, "collect", again)
        monkeypatch.setattr(rp, "analyze", again)
        html = rp.build_report(store=store, analysis=res)
        mean = res.descriptives["LISC"]["mean"]
        assert f"{mean:.4f}" in html and "felt unwell" in html
        with pytest.raises(AssertionError, match="again"):
            rp.build_report(store=store)        # without one it analyses (patched here)
    finally:
        store.close()
