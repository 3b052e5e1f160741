"""A study on its first day (issue 22 §11): analyze, report and export work at every stage
and say what is not there yet. Before issue 22 each command ended in a traceback
(``KeyError: 'subject'``) as soon as a study had no run."""
import csv

import pandas as pd
import pytest

from app.cli import main
from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.service import create_study, enrol, load_study

STAGES = ("no subjects", "subjects without runs", "only practice", "one condition done")


def _study_at(db: str, stage: str) -> None:
    store = st.open_store(db)
    sid = create_study(store=store, config=StudyConfig(name="first day"))
    study = load_study(store=store, study_id=sid)
    proto = study.protocol
    if stage != "no subjects":
        subs = [enrol(store=store, study=study, code=c) for c in ("A1", "A2")]
        for s in subs if stage != "subjects without runs" else ():
            proto.consent(s.id)
            proto.instructions_done(s.id)
            run, _ = proto.start_run(s.id)           # the familiarisation
            proto.complete_run(run.id, rmse=0.2, n_samples=0)
            if stage == "one condition done":
                while proto.current(s.id).kind == "run":
                    run, _ = proto.start_run(s.id)
                    proto.complete_run(run.id, rmse=0.1, n_samples=0)
                proto.submit_questionnaire(s.id, {"Q1": 5, "Q2": 5, "Q3": 5}, notes="ok")
    store.close()


@pytest.mark.parametrize("stage", STAGES)
def test_every_data_command_works_at_any_stage(tmp_path, capsys, stage):
    db = str(tmp_path / "lisc.db")
    _study_at(db, stage)
    assert main(["analyze", "--db", db]) == 0
    out = capsys.readouterr().out
    assert "no complete subject yet" in out and "Traceback" not in out
    assert main(["analyze", "--db", db, "--json"]) == 0
    capsys.readouterr()
    report = tmp_path / "r.html"
    assert main(["report", "--db", db, "--out", str(report)]) == 0
    html = report.read_text()
    assert "no complete subject yet" in html
    assert main(["export", "--db", db, "--out", str(tmp_path / "ex")]) == 0
    capsys.readouterr()
    n_subjects = 0 if stage == "no subjects" else 2
    runs_expected = {"no subjects": 0, "subjects without runs": 0, "only practice": 2,
                     "one condition done": 2 * 3}[stage]
    for name, cols in (("subjects.csv", "subject"), ("runs.csv", "run_id"),
                       ("questionnaires.csv", "condition"), ("samples.csv", "run_id"),
                       ("events.csv", "kind")):
        path = tmp_path / "ex" / name
        frame = pd.read_csv(path)
        assert cols in frame.columns, (name, list(frame.columns))   # the header is there
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        assert rows and cols in rows[0]
        if name == "subjects.csv":
            assert len(frame) == n_subjects
        if name == "runs.csv":
            assert len(frame) == runs_expected, stage


@pytest.mark.parametrize("content", [b"", b"not a database at all\n"])
@pytest.mark.parametrize("command", ["analyze", "report", "export", "plan"])
def test_data_commands_refuse_a_file_that_is_no_lisc_database(tmp_path, capsys, content,
                                                               command):
    """Issue 22 §10: `lisc analyze --db` on an empty file wrote a schema into it."""
    f = tmp_path / "x.db"
    f.write_bytes(content)
    args = {"analyze": ["analyze", "--db", str(f)],
            "report": ["report", "--db", str(f), "--out", str(tmp_path / "r.html")],
            "export": ["export", "--db", str(f), "--out", str(tmp_path / "ex")],
            "plan": ["plan", "--from", str(f)]}[command]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "no lisc database" in err and "Traceback" not in err, err
    assert f.read_bytes() == content                     # untouched
    assert not (tmp_path / "ex").exists() and not (tmp_path / "r.html").exists()
    # and a missing file is named as such (nothing is created at its path)
    missing = tmp_path / "missing.db"
    assert main([a if a != str(f) else str(missing) for a in args]) == 2
    assert not missing.exists()
    capsys.readouterr()


def test_export_refuses_a_non_empty_folder_and_never_follows_a_link(tmp_path, capsys):
    """Issue 22 §10: the export kept unrelated files and wrote through a symlink named
    runs.csv."""
    db = str(tmp_path / "lisc.db")
    _study_at(db, "only practice")
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (out / "runs.csv").symlink_to(victim)
    (out / "mine.txt").write_text("unrelated\n")
    assert main(["export", "--db", db, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lisc: error: --out: folder ") and "--force" in err
    assert victim.read_text() == "precious\n"
    assert main(["export", "--db", db, "--out", str(out), "--force"]) == 0
    capsys.readouterr()
    assert victim.read_text() == "precious\n"               # the link was replaced, not followed
    assert not (out / "runs.csv").is_symlink() and "run_id" in (out / "runs.csv").read_text()
    assert (out / "mine.txt").read_text() == "unrelated\n"  # --force keeps what is not ours
