"""An online study's enrolment link (issue 24 §1, §4, part of §5 and §6): ``/join/<key>``
with the platform's participant id, the same id back to the same session, the quota that
closes the link, the completion code and address at the end, the dashboard's link and
counts, and the export's keyed hash instead of the id."""
import csv
import io
import threading
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.bot import InProcess, SubjectBot, condition_names_in
from app.config import Settings
from app.main import create_app
from study import storage as st
from study.protocol.config import StudyConfig, parse_config
from study.protocol.enrolment import participant_id_problem
from study.protocol.fields import ConfigError
from study.protocol.service import create_study, join, load_study

TOKEN = "join-session-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
STUDY = ('name = "online"\nseed = 3\nfamiliarisation_s = 1.0\nrun_s = 1.0\n'
         'trajectories = ["step"]\nmax_stale_fraction = 0.1\n'
         '[enrolment]\nopen = true\nplatform = "prolific"\nquota = 2\n'
         'completion_url = "https://app.prolific.com/submissions/complete?cc={code}"\n'
         'no_code_url = "https://app.prolific.com/submissions/complete?cc=NOCODE"\n')


@pytest.fixture
def client(tmp_path):
    (tmp_path / "study.toml").write_text(STUDY)
    app = create_app(Settings(db=str(tmp_path / "lisc.db"), study=str(tmp_path / "study.toml"),
                              viewer=False, token=TOKEN, countdown_s=0.0, state_every=1))
    with TestClient(app, follow_redirects=False) as c:
        yield c


def _link(client) -> str:
    r = client.post("/api/x/studies/1/join-link", json={}, headers=AUTH)
    assert r.status_code == 200, r.text
    return r.json()["path"]


def test_the_link_enrols_once_per_participant_and_closes_at_the_quota(client):
    before = client.get("/api/x/studies/1/join-link", headers=AUTH).json()
    assert before["open"] and before["path"] is None and before["id_param"] == "PROLIFIC_PID"
    path = _link(client)
    # no id: a page that names the parameter; no subject
    r = client.get(path)
    assert r.status_code == 400 and "PROLIFIC_PID" in r.text and "<html" in r.text
    r = client.get(path + "?PROLIFIC_PID=<script>alert(1)</script>")
    assert r.status_code == 400 and "<script>" not in r.text     # refused, and escaped
    # an id: a subject, and the redirect to their own link; the same id: the same subject
    r = client.get(path + "?PROLIFIC_PID=5f0a1b2c3d4e5f6a7b8c9d0e&STUDY_ID=s1&SESSION_ID=x1"
                          "&other=dropped")
    assert r.status_code == 303 and r.headers["location"].startswith("/s/")
    first = r.headers["location"]
    again = client.get(path + "?PROLIFIC_PID=5f0a1b2c3d4e5f6a7b8c9d0e&SESSION_ID=x2")
    assert again.headers["location"] == first
    store = client.app.state.lisc.store
    subs = st.list_subjects(store=store, study_id=1)
    assert len(subs) == 1 and subs[0].participant_id == "5f0a1b2c3d4e5f6a7b8c9d0e"
    assert subs[0].join_params == {"STUDY_ID": "s1", "SESSION_ID": "x1"}   # as first joined
    assert subs[0].code == "web-0001" and len(subs[0].completion_code) == 8
    # two people complete the study: the third is turned away, the first two still return
    bots = []
    for pid, loc in (("5f0a1b2c3d4e5f6a7b8c9d0e", first), ("P2", None)):
        loc = loc or client.get(path + f"?PROLIFIC_PID={pid}").headers["location"]
        bot = SubjectBot(InProcess(client), loc.rsplit("/", 1)[-1],
                         rng=np.random.default_rng(len(bots)), hz=30.0, max_drive_s=30.0)
        assert bot.run_session(checks=False)["step"] == "done"
        end = bot.state()["completion"]
        code = st.get_subject_by_token(store=store, token=bot.token).completion_code
        assert end == {"code": code,
                       "url": f"https://app.prolific.com/submissions/complete?cc={code}"}
        bots.append(bot)
    assert condition_names_in([t for b in bots for t in b.received]) == []
    full = client.get(path + "?PROLIFIC_PID=P3")
    assert full.status_code == 410 and "This study is full" in full.text
    assert 'href="https://app.prolific.com/submissions/complete?cc=NOCODE"' in full.text
    assert client.get(path + "?PROLIFIC_PID=P2").status_code == 303
    counts = client.get("/api/x/studies/1/join-link", headers=AUTH).json()["counts"]
    assert counts == {"joined": 2, "complete": 2, "withdrawn": 0, "abandoned": 0,
                      "in_progress": 0, "screened_out": 0}
    # a new link: the old one stops working; a lab subject has no completion code
    new = _link(client)
    assert new != path and client.get(path + "?PROLIFIC_PID=P2").status_code == 404
    assert client.get(new + "?PROLIFIC_PID=P2").headers["location"] == \
        client.get(new + "?PROLIFIC_PID=P2").headers["location"]


def test_a_withdrawn_participant_gets_the_no_code_path(client):
    path = _link(client)
    loc = client.get(path + "?PROLIFIC_PID=W1").headers["location"]
    sid = st.list_subjects(store=client.app.state.lisc.store, study_id=1)[0].id
    assert client.post(f"/api/x/subjects/{sid}/withdraw", json={"reason": "asked to stop"},
                       headers=AUTH).status_code == 200
    state = client.get(f"/api/s/{loc.rsplit('/', 1)[-1]}/state").json()
    assert state["withdrawn"] and state["completion"] == {
        "code": None, "url": "https://app.prolific.com/submissions/complete?cc=NOCODE"}
    back = client.get(path + "?PROLIFIC_PID=W1")
    assert back.status_code == 410 and "You have left this study" in back.text


def test_the_export_holds_a_keyed_hash_not_the_id(client):
    path = _link(client)
    for pid in ("ALPHA1", "BETA22"):
        client.get(path + f"?PROLIFIC_PID={pid}")
    z = client.get("/api/x/studies/1/export", headers=AUTH)
    assert z.status_code == 200
    with zipfile.ZipFile(io.BytesIO(z.content)) as f:
        blob = b"".join(f.read(n) for n in f.namelist())
        rows = list(csv.DictReader(io.StringIO(f.read("subjects.csv").decode())))
    assert b"ALPHA1" not in blob and b"BETA22" not in blob
    hashes = [r["participant_hash"] for r in rows]
    assert len(set(hashes)) == 2 and all(len(h) == 16 for h in hashes)
    assert all(len(r["completion_code"]) == 8 for r in rows)


def test_a_lab_study_has_no_link(tmp_path):
    app = create_app(Settings(db=str(tmp_path / "lisc.db"), viewer=False, token=TOKEN))
    with TestClient(app) as c:
        got = c.get("/api/x/studies/1/join-link", headers=AUTH).json()
        assert got["open"] is False and got["path"] is None
        r = c.post("/api/x/studies/1/join-link", json={}, headers=AUTH)
        assert r.status_code == 409 and "[enrolment] open = true" in r.json()["detail"]
        assert c.get("/join/" + "x" * 24).status_code == 404


@pytest.mark.parametrize("table, msg", [
    ({"open": "yes"}, "enrolment.open: expected true or false"),
    ({"platform": "qualtrics"}, "enrolment.platform: expected one of"),
    ({"quota": 0}, "enrolment.quota: expected a whole number"),
    ({"id_param": "a b"}, "enrolment.id_param: expected a query parameter"),
    ({"completion_url": "javascript:alert(1)"}, "enrolment.completion_url: expected an http"),
    ({"completion_url": "https://x.org/{id}"}, "only {code} may stand in braces"),
    ({"bogus": 1}, "enrolment: unknown field"),
])
def test_a_bad_enrolment_table_is_named(table, msg):
    with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace("{", r"\{")
                       .replace("}", r"\}")):
        parse_config({"enrolment": table})


def test_presets_and_a_stored_config_round_trip():
    c = parse_config({"enrolment": {"open": True, "platform": "mturk"}})
    assert (c.enrolment.id_param, c.enrolment.keep_params) == ("workerId",
                                                               ("assignmentId", "hitId"))
    assert StudyConfig.from_dict(c.to_dict()) == c
    assert participant_id_problem("A" * 129, "workerId") is not None
    assert participant_id_problem("A1B2C3D4E5F6G7", "workerId") is None


def test_concurrent_joins_allocate_once_per_participant(any_db):
    """20 people open the link at once, and one of them in 5 tabs: 20 subjects, each with
    their own enrolment index, and the 5 tabs all get that one subject."""
    store = st.open_store(any_db)
    study = load_study(store=store, study_id=create_study(
        store=store, config=parse_config({"enrolment": {"open": True}})))
    stores = [st.open_store(any_db) for _ in range(24)]
    got, errors = [], []
    go = threading.Barrier(24)

    def one(i):
        try:
            go.wait()
            pid = f"P{i}" if i < 20 else "P0"
            got.append((pid, *join(store=stores[i], study=study, participant_id=pid,
                                   params={})))
        except Exception as exc:   # the assertion below shows it
            errors.append(exc)
    threads = [threading.Thread(target=one, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    try:
        assert errors == []
        subs = st.list_subjects(store=store, study_id=study.id)
        assert len(subs) == 20 and sorted(s.idx for s in subs) == list(range(20))
        assert sum(created for _, _, created in got) == 20
        assert len({s.id for pid, s, _ in got if pid == "P0"}) == 1
    finally:
        for s in stores + [store]:
            s.close()


def test_the_cli_export_adds_the_ids_only_when_asked_and_redacts_notes(client, tmp_path):
    from app.cli import main
    path = _link(client)
    loc = client.get(path + "?PROLIFIC_PID=GAMMA333").headers["location"]
    bot = SubjectBot(InProcess(client), loc.rsplit("/", 1)[-1], rng=np.random.default_rng(5),
                     hz=30.0, max_drive_s=30.0)
    assert bot.run_session(checks=False)["step"] == "done"
    client.app.state.lisc.writer.flush()
    db = client.app.state.lisc.settings.db

    def bundle(*flags):
        out = tmp_path / ("x" + "".join(flags).replace("-", ""))
        assert main(["export", "--db", db, "--out", str(out), *flags]) == 0
        rows = list(csv.DictReader(open(out / "subjects.csv", encoding="utf-8")))
        qs = list(csv.DictReader(open(out / "questionnaires.csv", encoding="utf-8")))
        blob = b"".join(p.read_bytes() for p in out.iterdir())
        return rows, qs, blob, (out / "README.md").read_text()
    rows, qs, blob, readme = bundle()
    assert b"GAMMA333" not in blob and "participant_id" not in rows[0]
    assert "platform ids are not in this bundle" in readme
    assert rows[0]["final_notes"] and any(q["notes"] for q in qs)   # the bot wrote notes
    rows, qs, blob, readme = bundle("--with-ids")
    assert rows[0]["participant_id"] == "GAMMA333"
    assert "This bundle holds the online participants' platform ids" in readme
    rows, qs, blob, readme = bundle("--redact")
    assert rows[0]["final_notes"] == "" and all(q["notes"] == "" for q in qs)
    assert "free-text notes were left out" in readme and b"GAMMA333" not in blob


def test_an_idle_participant_is_abandoned_and_their_slot_goes_to_the_next(client):
    """Abandonment on a virtual clock (issue 24 §3): idle past ``abandon_after_min`` (30)
    with no socket open, an online subject is withdrawn as abandoned, with an audit event;
    their slot goes to the next person; coming back they see a page that says so. One who
    is connected, one who is complete and a lab subject are never abandoned."""
    from app.main import abandon_now
    from study.protocol.service import abandon_inactive
    state = client.app.state.lisc
    store = state.store
    path = _link(client)
    toks = {pid: client.get(path + f"?PROLIFIC_PID={pid}").headers["location"].rsplit("/", 1)[-1]
            for pid in ("IDLE1", "LIVE1", "DONE1")}
    lab = client.post("/api/x/studies/1/subjects", json={"code": "LAB1"}, headers=AUTH).json()
    bot = SubjectBot(InProcess(client), toks["DONE1"], rng=np.random.default_rng(2), hz=30.0,
                     max_drive_s=30.0)
    assert bot.run_session(checks=False)["step"] == "done"
    state.writer.flush()
    by = {s.participant_id: s for s in st.list_subjects(store=store, study_id=1)}
    t0 = max(s.last_seen_at or s.created_at for s in by.values() if s.participant_id)
    study = state.study(1)
    assert abandon_inactive(store=store, study=study, now=t0 + 29 * 60) == []
    later = t0 + 31 * 60
    live = by["LIVE1"].id
    gone = abandon_inactive(store=store, study=study, now=later, active={live})
    assert gone == [by["IDLE1"].id]
    idle = st.get_subject(store=store, subject_id=by["IDLE1"].id)
    assert idle.withdrawn and idle.abandoned_at == later
    assert idle.withdrawn_reason == "abandoned: no activity for 30 min"
    ev = [e for e in st.list_events(store=store, subject_id=idle.id)
          if e.kind == "subject_abandoned"]
    assert len(ev) == 1 and ev[0].detail["slot"] == idle.slot
    assert not st.get_subject(store=store, subject_id=lab["id"]).withdrawn
    # the freed slot goes to the next person who joins
    nxt = client.get(path + "?PROLIFIC_PID=NEXT1").headers["location"].rsplit("/", 1)[-1]
    assert st.get_subject_by_token(store=store, token=nxt).slot == idle.slot
    # coming back: the link and their own page say the session has ended
    back = client.get(path + "?PROLIFIC_PID=IDLE1")
    assert back.status_code == 410 and "This session has ended" in back.text
    page = client.get(f"/api/s/{toks['IDLE1']}/state").json()
    assert page["withdrawn"] and page["abandoned"] and page["step"] == "done"
    counts = client.get("/api/x/studies/1/join-link", headers=AUTH).json()["counts"]
    assert counts["abandoned"] == 1 and counts["complete"] == 1
    # the app's sweep uses the same rule, with the open sockets as the active ones
    assert abandon_now(state) == []       # everyone left was heard from just now


def test_the_link_has_a_qr_code_of_its_full_address(client):
    import segno
    qr = "/api/x/studies/1/join-link/qr.svg"
    assert client.get(qr, headers=AUTH).status_code == 404           # no link yet
    path = _link(client)
    r = client.get(qr, headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    want = io.BytesIO()
    segno.make("http://testserver" + path, error="m").save(want, kind="svg", scale=4,
                                                            dark="#111", light="#fff")
    assert r.content == want.getvalue() and b'xmlns="http://www.w3.org/2000/svg"' in r.content
    _link(client)                                                      # a new link
    assert client.get(qr, headers=AUTH).text != r.text
    assert client.get(qr).status_code == 401                           # the experimenter's
