"""Issue 22 §6, end to end: hostile text in every free-text field a person can fill (the
subject's code and gender, the questionnaire's and the final notes, withdraw and restart
reasons, the study's name and item texts), exported through the dashboard's zip and through
``lisc export``, then every cell of every CSV read back with the csv module and pandas.
Before issue 22 the dashboard's zip and the CLI wrote formula cells unprefixed under pandas 3,
and a bare CR split a questionnaire row in two."""
import csv
import io
import zipfile

import pandas as pd
from fastapi.testclient import TestClient

from app.cli import main
from app.config import Settings
from app.main import create_app

TOKEN = "export-hostile-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FORMULA = ("=", "+", "-", "@", "\t", "\r")
HOSTILE = ['=HYPERLINK("http://attacker.invalid/?"&A2,"x")', "+1+1", "-2+3", "@SUM(A1:A9)",
           "\t=1", "\r=1", "bare\rCR", "line\nfeed", "cr\r\nlf", 'quote " and, comma',
           "=1\r\n=2"]
STUDY = """name = "=cmd|' /C calc'!A0"
seed = 5
familiarisation_s = 1.0
run_s = 1.0
[[items]]
id = "Q1"
text = "+tricky\\rtext"
low = "-low"
high = "@high"
"""


def _hostile(i: int) -> str:
    return HOSTILE[i % len(HOSTILE)]


def _drive_study(client, store, protocol) -> int:
    """Subjects with hostile text everywhere; returns the questionnaire rows written."""
    n_q = 0
    for i in range(len(HOSTILE)):
        r = client.post("/api/x/studies/1/subjects", headers=AUTH,
                        json={"code": f"-{i}-{i}", "gender": _hostile(i)[:32]})
        assert r.status_code == 200, r.text
        sid, tok = r.json()["id"], r.json()["link"].split("/")[-1]
        for step in ("consent", "instructions"):
            assert client.post(f"/api/s/{tok}/{step}", json={}).status_code == 200
        run, _ = protocol.start_run(sid)                 # the familiarisation
        protocol.complete_run(run.id, rmse=0.2, n_samples=0)
        run, _ = protocol.start_run(sid)                 # the first trial run…
        protocol.complete_run(run.id, rmse=0.1, n_samples=0)
        r = client.post(f"/api/x/subjects/{sid}/restart", headers=AUTH,
                        json={"reason": _hostile(i + 1)})   # … asked again
        assert r.status_code == 200, r.text
        while protocol.current(sid).kind == "run":
            run, _ = protocol.start_run(sid)
            protocol.complete_run(run.id, rmse=0.1, n_samples=0)
        r = client.post(f"/api/s/{tok}/questionnaire",
                        json={"answers": {"Q1": 5}, "notes": _hostile(i + 2)})
        assert r.status_code == 200, r.text
        n_q += 1
        if i % 2:
            r = client.post(f"/api/x/subjects/{sid}/withdraw", headers=AUTH,
                            json={"reason": _hostile(i + 3)})
            assert r.status_code == 200, r.text
        else:
            while protocol.current(sid).kind != "final":
                step = protocol.current(sid)
                if step.kind == "run":
                    run, _ = protocol.start_run(sid)
                    protocol.complete_run(run.id, rmse=0.1, n_samples=0)
                else:
                    r = client.post(f"/api/s/{tok}/questionnaire",
                                    json={"answers": {"Q1": 4}, "notes": _hostile(i + 4)})
                    assert r.status_code == 200
                    n_q += 1
            r = client.post(f"/api/s/{tok}/final", json={"notes": _hostile(i + 5)})
            assert r.status_code == 200, r.text
    return n_q


def _check_tables(files: dict, n_subjects: int, n_q: int) -> int:
    """Every cell of every CSV: no live formula; row counts equal with csv and pandas."""
    checked = 0
    for name, data in files.items():
        if not name.endswith(".csv"):
            continue
        text = data.decode("utf-8")
        rows = list(csv.reader(io.StringIO(text, newline="")))
        frame = pd.read_csv(io.StringIO(text, newline=""), keep_default_na=False, dtype=str)
        assert len(rows) - 1 == len(frame), (name, len(rows) - 1, len(frame))
        for row in rows:
            assert len(row) == len(rows[0]), (name, row)
            for cell in row:
                checked += 1
                if cell.startswith(FORMULA):
                    try:
                        float(cell)          # a negative number stays a number
                    except ValueError:
                        raise AssertionError(f"{name}: live formula cell {cell!r}") from None
        if name == "subjects.csv":
            assert len(frame) == n_subjects
            assert sorted(frame["subject"]) == sorted(f"'-{i}-{i}" for i in range(n_subjects))
        if name == "questionnaires.csv":
            assert len(frame) == n_q
    return checked


def test_hostile_text_is_inert_in_the_zip_and_the_cli_export(tmp_path, capsys):
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    db = tmp_path / "lisc.db"
    app = create_app(Settings(db=str(db), study=str(study), viewer=False, token=TOKEN,
                              countdown_s=0.0))
    with TestClient(app) as client:
        state = app.state.lisc
        n_q = _drive_study(client, state.store, state.study(1).protocol)
        r = client.get("/api/x/studies/1/export", headers=AUTH)
        assert r.status_code == 200
        with zipfile.ZipFile(io.BytesIO(r.content)) as z:
            zipped = {n: z.read(n) for n in z.namelist()}
    assert _check_tables(zipped, len(HOSTILE), n_q) > 1000
    out = tmp_path / "ex"
    assert main(["export", "--db", str(db), "--out", str(out)]) == 0
    capsys.readouterr()
    cli = {p.name: p.read_bytes() for p in out.iterdir()}
    assert _check_tables(cli, len(HOSTILE), n_q) > 1000
    # the notes come back whole (the prefix aside): a bare CR is inside its cell
    q = pd.read_csv(out / "questionnaires.csv", keep_default_na=False, dtype=str)
    assert "'\r=1" in set(q["notes"]) or "bare\rCR" in set(q["notes"])
