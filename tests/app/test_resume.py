"""A worker takes over a run whose worker died (issue 23 §4), in process: the app as a
worker on PostgreSQL, a run left 'running' with the samples a dead worker committed. The
subject's socket resumes it where those samples end (it ends complete, its samples
contiguous); samples that do not replay end it as interrupted (it is repeated), through the
one owner of a run's end."""
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.live.run import new_loop
from app.main import create_app
from study import storage as st
from study.protocol.steps import steps
from study.storage.writer import SampleWriter

TOKEN = "resume-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
STUDY = ('name = "resume"\nseed = 3\nfamiliarisation_s = 2.0\nrun_s = 1.0\n'
         'trajectories = ["step"]\nmax_stale_fraction = 0.1\n')


@pytest.fixture
def client(tmp_path, pg_url):
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(Settings(db=pg_url, study=str(tmp_path / "study.toml"), viewer=False,
                              token=TOKEN, countdown_s=0.0, state_every=1, worker="t1"))
    with TestClient(app) as c:
        yield c


def _left_by_a_dead_worker(client, code: str, k: int, tamper: bool = False):
    """A subject whose familiarisation run a worker drove for ``k`` ticks and committed,
    then died (the run stays 'running'); its token and run."""
    row = client.post("/api/x/studies/1/subjects", json={"code": code}, headers=AUTH).json()
    tok = row["link"].rsplit("/", 1)[-1]
    for step in ("consent", "instructions"):
        assert client.post(f"/api/s/{tok}/{step}", json={}).status_code == 200
    state = client.app.state.lisc
    study = state.study(1)
    run, step = study.protocol.start_run(row["id"])
    loop = new_loop(step, study)
    rng = np.random.default_rng(1)
    for i in range(k):
        loop.tick(rng.uniform(-1, 1, 2), stale=i == 3, lateness=0.001)
    rows = loop.samples[:k].copy()
    if tamper:
        rows[10, st.SAMPLE_COLUMNS.index("d_alpha")] += 0.01
    w = SampleWriter(state.settings.db)
    w.submit(run.id, rows)
    assert w.flush(10)
    w.close()
    return tok, run


def _drive(ws, until: str = "step_changed", limit: int = 2000) -> list:
    got = []
    for i in range(limit):
        ws.send_text(json.dumps({"type": "input", "axes": [0.2, -0.1], "seq": i + 1}))
        m = json.loads(ws.receive_text())
        got.append(m)
        if m["type"] == until:
            return got
    raise AssertionError(f"no {until} in {limit} messages")


def test_a_run_left_by_a_dead_worker_resumes_where_its_samples_end(client):
    tok, run = _left_by_a_dead_worker(client, "R1", k=30)
    with client.websocket_connect(f"/ws/s/{tok}") as ws:
        got = _drive(ws)
    states = [m for m in got if m["type"] == "state"]
    assert states[0]["t"] == pytest.approx(30 * 0.04)       # where its samples ended
    running = [m for m in states if m["phase"] == "running"]
    assert running and running[0]["t"] >= 30 * 0.04 - 1e-9
    store = client.app.state.lisc.store
    client.app.state.lisc.writer.flush()
    end = st.get_run(store=store, run_id=run.id)
    ks = st.get_samples(store=store, run_id=run.id)[:, 0].astype(int).tolist()
    assert end.status == "complete" and end.n_samples == 50 and ks == list(range(50))
    assert end.stale_samples >= 1           # the dead worker's stale sample is counted
    over = [e for e in st.list_events(store=store, subject_id=run.subject_id)
            if e.kind == "run_taken_over"]
    assert [e.detail for e in over] == [{"worker": "t1", "from": None, "k": 30}]
    s = st.get_subject(store=store, subject_id=run.subject_id)
    assert steps(s)[s.step].kind == "run"     # on to the first condition run


def test_samples_that_do_not_replay_end_the_run_as_interrupted(client):
    tok, run = _left_by_a_dead_worker(client, "R2", k=30, tamper=True)
    with client.websocket_connect(f"/ws/s/{tok}") as ws:
        m = json.loads(ws.receive_text())
    assert m["type"] == "step_changed" and "interrupted" in m["notice"]
    store = client.app.state.lisc.store
    client.app.state.lisc.writer.flush()
    end = st.get_run(store=store, run_id=run.id)
    assert end.status == "interrupted" and end.n_samples == 30
    assert end.reason.startswith("not resumed: replay: k = 10 differs")
    kinds = [e.kind for e in st.list_events(store=store, subject_id=run.subject_id)]
    assert "run_not_resumed" in kinds and "run_taken_over" not in kinds
    # the subject is still at that step: the next start is a new attempt
    s = st.get_subject(store=store, subject_id=run.subject_id)
    assert steps(s)[s.step].kind == "familiarisation"
