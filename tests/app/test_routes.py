"""The routes in-process: FastAPI's TestClient on the real app (its lifespan opens a real
store in a temporary folder; no viewer), with dependency overrides where a test needs a
part swapped. Most route behaviour is tested here, without a server process; the e2e
modules test what only a real process and a browser can show."""
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.bot import InProcess, SubjectBot, condition_names_in
from app.config import Settings
from app.deps import get_replays, require_experimenter
from app.main import create_app
from study import storage as st

TOKEN = "in-process-token-0123456789"
STUDY = 'name = "in-process"\nseed = 5\nfamiliarisation_s = 1.0\nrun_s = 1.0\n'
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _app(tmp_path, **settings):
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    return create_app(Settings(db=str(tmp_path / "lisc.db"), study=str(study), viewer=False,
                               token=TOKEN, **settings))


@pytest.fixture
def app(tmp_path):
    # A countdown as in a study: the page's input arrives before the first tick (without
    # one, a run's first sample could be stale, and 1 of a 1 s run's 25 is over the 2 %
    # that makes a trial run invalid).
    return _app(tmp_path, countdown_s=1.0, state_every=1)


@pytest.fixture
def client(app):
    with TestClient(app) as c:
        yield c


def _subject(client, code="R01"):
    r = client.post("/api/x/studies/1/subjects", json={"code": code}, headers=AUTH)
    assert r.status_code == 200, r.text
    row = r.json()
    return row, row["link"].split("/")[-1]


def test_the_experimenter_api_needs_the_token(client):
    assert client.get("/api/x/studies").status_code == 401
    assert client.get("/api/x/studies", headers={"Authorization": "Bearer wrong"}).status_code == 401
    r = client.get("/api/x/studies", headers=AUTH)
    assert r.status_code == 200
    assert [s["name"] for s in r.json()] == ["in-process"]



def test_the_ticks_route_serves_the_gc_pauses_as_a_histogram(client):
    """A load test's window of GC pauses is the difference of two of these."""
    import gc
    gc.collect()
    r = client.get("/api/x/ticks", headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["gc_count"] >= 1 and sum(body["gc_hist"].values()) == body["gc_count"]


def test_the_ticks_route_never_walks_the_frozen_heap(tmp_path, walks):
    """gc.get_freeze_count() walks the whole frozen heap with the GIL held: in the route it
    stopped every live run for 9–16 ms inside each load-test window. The route gives the
    freezer's bound instead."""
    import gc
    try:
        with TestClient(_app(tmp_path, freeze_survivors=True)) as c:
            before = len(walks)                 # the freezer's count at start-up
            r = c.get("/api/x/ticks", headers=AUTH)
            assert r.status_code == 200, r.text
            body = r.json()
            assert len(walks) == before
            assert body["gc_frozen_at_most"] >= 0 and body["gc_frozen_counts"] == 1
    finally:
        gc.unfreeze()


def test_an_override_replaces_the_authentication(app):
    """Routes take their parts as dependencies: overriding one changes the route."""
    app.dependency_overrides[require_experimenter] = lambda: None
    with TestClient(app) as c:
        assert c.get("/api/x/studies").status_code == 200
    app.dependency_overrides.clear()
    with TestClient(app) as c:
        assert c.get("/api/x/studies").status_code == 401


def test_a_subject_walks_consent_and_instructions_and_steps_are_enforced(client):
    row, tok = _subject(client)
    assert row["step"] == "consent" and row["can"]["withdraw"]
    st_ = client.get(f"/api/s/{tok}/state").json()
    assert st_["step"] == "consent" and st_["n_runs"] == 6 and st_["run"] == 0
    assert client.post(f"/api/s/{tok}/instructions", json={}).status_code == 409  # not yet
    assert client.post(f"/api/s/{tok}/consent", json={}).json() == {"ok": True}
    assert client.post(f"/api/s/{tok}/consent", json={}).status_code == 409      # done once
    assert client.post(f"/api/s/{tok}/instructions", json={}).json() == {"ok": True}
    assert client.get(f"/api/s/{tok}/state").json()["step"] == "familiarisation"
    kinds = [e.kind for e in st.list_events(store=client.app.state.lisc.store,
                                             subject_id=row["id"])]
    assert kinds[:3] == ["subject_added", "consented", "instructions_read"]


def test_errors_are_mapped_one_way(client):
    assert client.get("/api/s/not-a-token/state").status_code == 404
    r = client.post("/api/x/subjects/999/withdraw", json={"reason": "x"}, headers=AUTH)
    assert r.status_code == 404 and "no subject 999" in r.json()["detail"]
    row, _ = _subject(client)
    r = client.post("/api/x/studies/1/subjects", json={"code": "R01"}, headers=AUTH)
    assert r.status_code == 409 and "already exists" in r.json()["detail"]
    r = client.post("/api/x/studies/1/subjects", json={"code": 5}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "code"
    r = client.post(f"/api/x/subjects/{row['id']}/pause", json={"reason": "x"}, headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"] == "no active run"


def test_withdrawal_ends_the_subjects_session(client):
    row, tok = _subject(client)
    r = client.post(f"/api/x/subjects/{row['id']}/withdraw", json={"reason": "unwell"},
                    headers=AUTH)
    assert r.json() == {"ok": True}
    assert client.get(f"/api/s/{tok}/state").json()["step"] == "done"
    rows = client.get("/api/x/studies/1/subjects", headers=AUTH).json()
    assert rows[0]["withdrawn"] and rows[0]["withdrawn_reason"] == "unwell"
    assert not any(rows[0]["can"][k] for k in ("pause", "resume", "abort", "restart", "withdraw"))


def test_replays_are_refused_without_a_viewer_and_reach_the_registry_with_one(client):
    store = client.app.state.lisc.store
    row, tok = _subject(client)
    for step in ("consent", "instructions"):
        client.post(f"/api/s/{tok}/{step}", json={})
    run, _ = client.app.state.lisc.study(1).protocol.start_run(row["id"])
    r = client.post(f"/api/x/runs/{run.id}/replay", json={}, headers=AUTH)
    assert r.status_code == 409 and "viewer is disabled" in r.json()["detail"]

    class Registry:
        opened = []

        def open(self, run_row):
            self.opened.append(run_row)
            return "key-1"

        def close(self, key):
            return key == "key-1"
    client.app.dependency_overrides[get_replays] = Registry
    try:
        r = client.post(f"/api/x/runs/{run.id}/replay", json={}, headers=AUTH)
        assert r.json() == {"key": "key-1", "n": 0, "dt": 0.04}
        assert Registry.opened[0] == st.get_run(store=store, run_id=run.id)
        assert client.post("/api/x/replay/key-1/close", json={}, headers=AUTH).json() == {"ok": True}
        assert client.post("/api/x/replay/other/close", json={}, headers=AUTH).status_code == 404
    finally:
        client.app.dependency_overrides.clear()


def _practice_and_first_trial(client, tok) -> list:
    """Through the practice and the first trial run as a page does (the bot sends its
    input 30 times a second, not in step with the frames: a late frame must not make the
    input late); every frame the subject's side received."""
    bot = SubjectBot(InProcess(client), tok, hz=30.0, max_drive_s=20.0)
    for step in ("consent", "instructions"):
        bot.expect("POST", f"/api/s/{tok}/{step}", {})
    with InProcess(client).socket(f"/ws/s/{tok}") as ws:
        bot.drive(ws, "familiarisation")      # condition None
        bot.drive(ws, "run")                  # the first trial run: a real condition
    return [f for f in bot.received if f.startswith("{")]


def test_a_familiarisation_and_a_trial_run_over_the_socket(client):
    """The live run in-process: start over the websocket, hold an input, and the run ends
    complete with all its samples, the step moves on; through the practice and the first
    trial run (whose condition is NC, FISC or LISC) no frame names a condition."""
    row, tok = _subject(client)
    frames = _practice_and_first_trial(client, tok)
    store = client.app.state.lisc.store
    runs = st.list_runs(store=store, subject_id=row["id"])
    assert [(r.kind, r.status, r.n_samples) for r in runs] == [
        ("familiarisation", "complete", 25), ("trial", "complete", 25)]
    assert runs[1].condition in ("NC", "FISC", "LISC")
    x = st.get_samples(store=store, run_id=runs[0].id)
    col = st.SAMPLE_COLUMNS.index
    # the bot's steering arrived and was applied: no stale input after the first sample
    assert len(x) == 25 and not x[1:, col("stale")].any()
    assert np.abs(x[1:, col("axis_0")]).max() > 0.01
    assert sum('"phase":"running"' in f.replace(" ", "") for f in frames) >= 40
    assert condition_names_in(frames) == [], condition_names_in(frames)


def test_the_blinding_check_catches_a_planted_leak(client, monkeypatch):
    """The check above can fail: with a state message that carries the run's condition
    (the defect planted here), it finds the name."""
    from app.live.run import LiveRun
    honest = LiveRun.public_state

    def leaky(self):
        return {**honest(self), "mode": self.step.condition}
    monkeypatch.setattr(LiveRun, "public_state", leaky)
    _, tok = _subject(client)
    found = condition_names_in(_practice_and_first_trial(client, tok))
    assert len(found) == 1 and found[0] in ("NC", "FISC", "LISC"), found


def test_a_rejected_message_is_counted_and_the_socket_stays_open(client):
    row, tok = _subject(client)
    with client.websocket_connect(f"/ws/s/{tok}") as ws:
        ws.send_text('{"type": "input", "axes": [9, 9]}')
        assert json.loads(ws.receive_text())["type"] == "error"
        ws.send_text(json.dumps({"type": "ping"}))
        assert json.loads(ws.receive_text()) == {"type": "pong"}
    health = client.get("/api/x/health", headers=AUTH).json()
    assert health["rejected_messages"] == 1 and health["ok"]


def test_a_second_tab_is_refused(client):
    """A page that answers the server's probe keeps its session: the second tab is
    refused (the page's socket worker answers; here the test does)."""
    _, tok = _subject(client)
    with client.websocket_connect(f"/ws/s/{tok}") as first:
        with client.websocket_connect(f"/ws/s/{tok}") as second:
            assert json.loads(first.receive_text()) == {"type": "probe"}
            first.send_text('{"type": "ping"}')
            assert json.loads(second.receive_text())["type"] == "refused"
        assert json.loads(first.receive_text()) == {"type": "pong"}   # still connected


def test_a_reconnect_replaces_a_silently_dead_socket(client):
    """Issue 22 §2: a socket whose network path died without FIN or RST looks open; the
    page reconnected at once, got 'already open in another tab' and stayed there. A socket
    that does not answer the probe within a second is replaced by the newer connection."""
    from starlette.websockets import WebSocketDisconnect
    row, tok = _subject(client)
    for step in ("consent", "instructions"):
        client.post(f"/api/s/{tok}/{step}", json={})
    with client.websocket_connect(f"/ws/s/{tok}") as dead:     # never answers again
        t0 = time.monotonic()
        with client.websocket_connect(f"/ws/s/{tok}") as fresh:
            fresh.send_text('{"type": "ping"}')
            assert json.loads(fresh.receive_text()) == {"type": "pong"}
            took = time.monotonic() - t0
            assert took < 2.0, took
            fresh.send_text('{"type": "start"}')
            kinds = set()
            while "viewer" not in kinds and "state" not in kinds:
                kinds.add(json.loads(fresh.receive_text())["type"])
        assert json.loads(dead.receive_text()) == {"type": "probe"}
        with pytest.raises(WebSocketDisconnect) as exc:
            while True:
                dead.receive_text()
        assert exc.value.code == 4000
    client.app.state.lisc.writer.flush()
    kinds = [e.kind for e in st.list_events(store=client.app.state.lisc.store,
                                             subject_id=row["id"])]
    assert "socket_replaced" in kinds
