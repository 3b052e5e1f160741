"""Whole blinded sessions in the fast layer (issue 25 §5): headless subjects
(:class:`app.bot.SubjectBot`) live every step through the app's HTTP API and websocket
in-process, every text they receive is scanned for condition names, and the study ends in
the experimenter's analysis, report and export — the path a researcher takes."""
import csv
import io
import json
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.bot import InProcess, SubjectBot, condition_names_in
from app.config import Settings
from app.main import create_app
from study import storage as st

TOKEN = "bot-session-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# One course per condition keeps a session at 1 + 3 drives of 1 s. A run's first tick may
# come before the input that followed its start message (as for a person's page): one stale
# sample in 25 is 4 %, over the default 2 % limit a 100 s run never notices.
STUDY = ('name = "bots"\nseed = 3\nfamiliarisation_s = 1.0\nrun_s = 1.0\n'
         'trajectories = ["step"]\nmax_stale_fraction = 0.1\n')


@pytest.fixture
def client(tmp_path):
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(Settings(db=str(tmp_path / "lisc.db"), study=str(tmp_path / "study.toml"),
                              viewer=False, token=TOKEN, countdown_s=0.0, state_every=1))
    with TestClient(app) as c:
        yield c


def _sessions(client, n: int, prefix: str = "B", seed: int = 7) -> list:
    """``n`` headless subjects added by the experimenter, each through a whole session."""
    bots = []
    for i in range(n):
        row = client.post("/api/x/studies/1/subjects", json={"code": f"{prefix}{i + 1:02d}"},
                          headers=AUTH).json()
        bot = SubjectBot(InProcess(client), row["link"].rsplit("/", 1)[-1],
                         rng=np.random.default_rng([seed, i]), code=row["code"], hz=30.0,
                         max_drive_s=30.0)
        assert bot.run_session() == {"subject": row["code"], "runs": 4, "step": "done"}
        bots.append(bot)
    return bots


def test_blinded_sessions_end_in_the_analysis_report_and_export(client):
    bots = _sessions(client, 3)
    store = client.app.state.lisc.store
    client.app.state.lisc.writer.flush()
    # every step the page takes out of order is refused, with a message
    for b in bots:
        assert [(p.rsplit("/", 1)[-1], code) for p, code, _ in b.refusals] == [
            ("instructions", 409), ("consent", 409), ("questionnaire", 409)]
    # the subject's side never received a condition name: HTTP bodies and socket frames
    seen = [t for b in bots for t in b.received]
    assert sum('"type":"state"' in t.replace(" ", "") for t in seen) > 3 * 4 * 20
    assert condition_names_in(seen) == []
    # the store has every run complete, with all its samples, and every questionnaire
    runs = st.list_runs(store=store, study_id=1)
    assert len(runs) == 12 and {r.status for r in runs} == {"complete"}
    for r in runs:
        assert r.n_samples == 25 == len(st.get_samples(store=store, run_id=r.id))
    assert {r.condition for r in runs if r.kind == "trial"} == {"NC", "FISC", "LISC"}
    assert len(st.list_questionnaires(store=store, study_id=1)) == 9
    # the experimenter's side: analysis, report, export
    a = client.get("/api/x/studies/1/analysis", headers=AUTH)
    assert a.status_code == 200, a.text
    res = a.json()
    assert res["n"] == 3 and set(res["descriptives"]) == {"NC", "FISC", "LISC"}
    assert res["H1"] is not None and 0 <= res["H1"]["p"] <= 1
    rep = client.get("/api/x/studies/1/report", headers=AUTH)
    assert rep.status_code == 200 and "<html" in rep.text.lower()
    assert "n = 3 complete subjects of 3 enrolled" in rep.text
    z = client.get("/api/x/studies/1/export", headers=AUTH)
    assert z.status_code == 200
    with zipfile.ZipFile(io.BytesIO(z.content)) as zf:
        runs_csv = list(csv.DictReader(io.StringIO(zf.read("runs.csv").decode())))
        study_json = json.loads(zf.read("study.json"))
    assert len(runs_csv) == 12 and all(r["status"] == "complete" for r in runs_csv)
    assert sorted({r["label"] for r in runs_csv}) == ["Controller A", "Controller B",
                                                      "Controller C", "Practice"]
    assert study_json["name"] == "bots"
    # the experimenter's read routes answer in their declared shapes (a drift is a 500)
    for path in ("/api/x/studies", "/api/x/studies/1/subjects", "/api/x/studies/1/runs",
                 f"/api/x/runs/{runs[-1].id}/samples", "/api/x/health", "/api/x/ticks",
                 f"/api/x/subjects/{runs[-1].subject_id}/live"):
        r = client.get(path, headers=AUTH)
        assert r.status_code == 200, (path, r.text)
    rows = client.get("/api/x/studies/1/subjects", headers=AUTH).json()
    assert [r["step"] for r in rows] == ["done"] * 3 and not any(r["can"]["abort"] for r in rows)
    assert client.get("/api/x/health", headers=AUTH).json()["writer"]["error"] is None


def test_every_experimenter_route_declares_its_response(client):
    """Issue 25 §4: every JSON route of the API has a response model (its schema is in
    the OpenAPI document); the report and the export are files."""
    spec = client.app.openapi()
    files = {"/api/x/studies/{study_id}/report", "/api/x/studies/{study_id}/export"}
    bare, checked = [], 0
    for path, ops in spec["paths"].items():
        if not path.startswith("/api/") or path in files:
            continue
        for method, op in ops.items():
            schema = op["responses"].get("200", {}).get("content", {}) \
                .get("application/json", {}).get("schema", {})
            checked += 1
            if not (schema.get("$ref") or schema.get("items", {}).get("$ref")):
                bare.append(f"{method.upper()} {path}")
    assert bare == [] and checked >= 20, (bare, checked)


def test_the_session_scan_catches_a_planted_leak(client, monkeypatch):
    """The scan above can fail: a state message that carries the run's condition (the
    defect planted here) is found in a bot's session."""
    from app.live.run import LiveRun
    honest = LiveRun.public_state
    monkeypatch.setattr(LiveRun, "public_state",
                        lambda self: {**honest(self), "mode": self.step.condition})
    (bot,) = _sessions(client, 1)
    assert set(condition_names_in(bot.received)) == {"NC", "FISC", "LISC"}


def test_must_fail_fails_when_the_server_allows_a_step_out_of_order(client):
    """``must_fail`` is a check: a step the server accepts makes it raise."""
    from app.bot import BotError
    row = client.post("/api/x/studies/1/subjects", json={"code": "B09"}, headers=AUTH).json()
    bot = SubjectBot(InProcess(client), row["link"].rsplit("/", 1)[-1])
    with pytest.raises(BotError, match="expected HTTP 409, got 200"):
        bot.must_fail("POST", f"/api/s/{bot.token}/consent", {})
