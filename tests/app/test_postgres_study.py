"""A study on PostgreSQL, end to end in-process (issue 23 §2): the app runs on a PostgreSQL
database (its store, its sample writer, its recovery), headless subjects live whole blinded
sessions, ``lisc db copy`` copies the study to SQLite and back and verifies each copy, and
analyze, report and export give the same numbers on the study and on its copies to 1e-12."""
import csv
import json
import math
import re

import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.config import Settings
from app.main import create_app
from study import storage as st
from study.analysis.analyze import analyze
from study.outputs.export import export_csv
from study.outputs.report import build_report
from study.storage.copy import content_digest, table_digests

from .test_session_bot import AUTH, STUDY, TOKEN, _sessions


@pytest.fixture(scope="module")
def pg_study(pg_cluster, tmp_path_factory):
    """A study of 3 headless subjects on PostgreSQL, made once: the tests only read it (a
    copy over it is refused and leaves it as it was)."""
    pg_url = pg_cluster.new_database()
    tmp_path = tmp_path_factory.mktemp("pg_study")
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(Settings(db=pg_url, study=str(tmp_path / "study.toml"), viewer=False,
                              token=TOKEN, countdown_s=0.0, state_every=1))
    with TestClient(app) as client:
        _sessions(client, 3, prefix="G", seed=11)
        assert client.app.state.lisc.writer.flush()
        health = client.get("/api/x/health", headers=AUTH).json()
        assert health["writer"]["error"] is None
    return pg_url


def _close(a, b, path="") -> list:
    """Where two JSON-like values differ beyond 1e-12 (relative, or absolute near 0)."""
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return [] if a is b else [path]
        if math.isnan(a) and math.isnan(b):
            return []
        return [] if math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12) else [f"{path}: {a} {b}"]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys"]
        return [d for k in a for d in _close(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _close(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} {b!r}"]


def test_a_study_on_postgresql_copies_to_sqlite_and_back_with_the_same_numbers(
        pg_study, pg_cluster, tmp_path, capsys):
    pg = st.open_store(pg_study)
    runs = st.list_runs(store=pg, study_id=1)
    assert len(runs) == 12 and {r.status for r in runs} == {"complete"}
    assert all(len(st.get_samples(store=pg, run_id=r.id)) == r.n_samples == 25 for r in runs)

    lite = tmp_path / "copy.db"
    assert main(["db", "copy", "--from", pg_study, "--to", str(lite)]) == 0
    out = capsys.readouterr().out
    assert "verified: every table has the same rows" in out and "samples" in out
    back = pg_cluster.new_database()
    assert main(["db", "copy", "--from", str(lite), "--to", back, "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["verified"] and shown["studies"] == [1]
    assert {t["table"]: t["rows"] for t in shown["tables"]}["samples"] == 12 * 25

    copy, again = st.open_store(str(lite)), st.open_store(back)
    try:
        digests = table_digests(pg)
        assert table_digests(copy) == digests == table_digests(again)
        assert content_digest(pg) == content_digest(copy)
        results = [analyze(store=s, study_id=1) for s in (pg, copy, again)]
        base = results[0].to_dict()
        assert base["n"] == 3 and base["H1"] is not None
        for r in results[1:]:
            assert _close(base, r.to_dict()) == []
        # the report's text and tables are the same but for the line naming the database
        # and its hash (its figures are drawn from the same numbers, with random SVG ids)
        # and the minute each was generated (the three may straddle one)
        reports = [build_report(store=s, analysis=r)
                   for s, r in zip((pg, copy, again), results)]
        strip = [[re.sub(r"Generated \d{4}-\d\d-\d\d \d\d:\d\d", "Generated …", ln)
                  for ln in re.sub(r"<svg.*?</svg>", "", rep, flags=re.S).splitlines()
                  if "SHA-256 of its" not in ln] for rep in reports]
        assert len(strip[0]) > 100 and any("<td" in ln for ln in strip[0])
        assert strip[0] == strip[1] == strip[2]
        assert "SHA-256 of its contents" in reports[0] and "SHA-256 of its file" in reports[1]
        assert pg.where in reports[0] and str(lite) in reports[1]
        # the export: every table file the same, value for value
        outs = []
        for name, s in (("pg", pg), ("lite", copy)):
            export_csv(store=s, out_dir=tmp_path / name, study_id=1)
            outs.append(tmp_path / name)
        csvs = sorted(p.name for p in outs[0].glob("*.csv"))
        assert "samples.csv" in csvs or any("sample" in c for c in csvs)
        for name in csvs:
            a = list(csv.reader((outs[0] / name).open()))
            b = list(csv.reader((outs[1] / name).open()))
            assert a == b, name
    finally:
        for s in (pg, copy, again):
            s.close()


def test_the_cli_reads_a_postgresql_study_and_refuses_a_copy_over_one(pg_study, tmp_path,
                                                                      capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["analyze", "--db", pg_study, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 3
    assert main(["report", "--db", pg_study, "--out", "r.html"]) == 0
    assert "SHA-256 of its contents" in (tmp_path / "r.html").read_text()
    capsys.readouterr()
    # a whole copy goes into an empty database only: nothing is merged or overwritten
    assert main(["db", "copy", "--from", pg_study, "--to", pg_study]) == 2
    assert "both the source and the destination" in capsys.readouterr().err
    lite = str(tmp_path / "c.db")
    assert main(["db", "copy", "--from", pg_study, "--to", lite]) == 0
    assert main(["db", "copy", "--from", pg_study, "--to", lite]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert main(["db", "copy", "--from", pg_study, "--to", lite, "--study-id", "1"]) == 2
    assert "already has studies id 1" in capsys.readouterr().err
    assert main(["db", "copy", "--from", pg_study, "--to", lite, "--study-id", "7"]) == 2
    assert "no study 7" in capsys.readouterr().err
    # a server that is not there: one line naming the option, and no folder named after it
    bad = "postgresql://lisc@127.0.0.1:1/none"
    for argv in (["analyze", "--db", bad], ["export", "--db", bad, "--out", "x"],
                 ["db", "digest", "--db", bad], ["db", "copy", "--from", lite, "--to", bad],
                 ["plan", "--from", bad]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("lisc: error: --") and "cannot connect" in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.db", "r.html"]


def test_a_pilot_into_postgresql_analyses_as_its_sqlite_twin(pg_url, tmp_path, capsys):
    """``lisc pilot --db postgresql://…`` goes through the real protocol and storage; the
    same seed into SQLite gives the same analysis."""
    cfg = tmp_path / "study.toml"
    assert main(["study", "init", str(cfg)]) == 0
    cfg.write_text(cfg.read_text().replace("run_s = 100.0", "run_s = 10.0").replace(
        "familiarisation_s = 250.0", "familiarisation_s = 2.0"))
    capsys.readouterr()
    lite = tmp_path / "p.db"
    for db in (pg_url, str(lite)):
        assert main(["pilot", "--subjects", "4", "--seed", "5", "--db", db, "--study",
                     str(cfg), "--json"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["db"] == db and shown["n_subjects"] == 4
    res = []
    for db in (pg_url, str(lite)):
        assert main(["analyze", "--db", db, "--json"]) == 0
        res.append(json.loads(capsys.readouterr().out))
    assert res[0]["n"] == 4
    assert _close(res[0], res[1]) == []
