"""Config, store, protocol: transitions persisted, nothing overwritten, resume after a crash."""
import sqlite3
import tomllib

import pytest

from study import storage as st
from study.protocol.config import DEFAULT_TOML, StudyConfig, load_config, parse_config
from study.protocol.fields import ConfigError
from study.protocol.steps import ProtocolError, plan_for_subject
from study.protocol.service import create_study, enrol, load_study


@pytest.fixture
def db(tmp_path):
    s = st.open_store(str(tmp_path / "study.db"))
    yield s
    s.close()


@pytest.fixture
def study(db):
    sid = create_study(store=db, config=StudyConfig(familiarisation_s=1.0, run_s=1.0))
    return load_study(store=db, study_id=sid)


def test_default_toml_is_the_default_config(tmp_path):
    assert parse_config(tomllib.loads(DEFAULT_TOML)) == StudyConfig()
    p = tmp_path / "s.toml"
    p.write_text(DEFAULT_TOML.replace("alpha_h2 = 0.05", "alpha_h2 = 1.5"))
    with pytest.raises(ConfigError, match="alpha_h2"):
        load_config(p)
    p.write_text(DEFAULT_TOML.replace("tost_rmse = [-0.1, 0.1]", "tost_rmse = [0.1, 0.2]"))
    with pytest.raises(ConfigError, match="tost_rmse"):
        load_config(p)
    p.write_text("colour = 'red'\n")
    with pytest.raises(ConfigError, match="unknown"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.toml")


def test_schema_version_and_wal(db):
    assert db.conn.execute("PRAGMA user_version").fetchone()[0] == st.SCHEMA_VERSION
    assert db.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in db.conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"studies", "subjects", "runs", "samples", "questionnaires", "events"} <= tables


def test_reopening_does_not_migrate_twice(tmp_path):
    p = str(tmp_path / "x.db")
    st.open_store(p).close()
    s = st.open_store(p)
    assert s.conn.execute("PRAGMA user_version").fetchone()[0] == st.SCHEMA_VERSION
    s.close()
    c = sqlite3.connect(p)
    c.execute("PRAGMA user_version = 99")
    c.close()
    with pytest.raises(st.StoreError, match="newer"):
        st.open_store(p)


def test_plan_reproducible_from_the_seed():
    cfg = StudyConfig(seed=7)
    assert plan_for_subject(cfg, 3) == plan_for_subject(cfg, 3)
    orders = {tuple(plan_for_subject(cfg, i)[1]) for i in range(6)}
    assert len(orders) == 6          # a block of 6 slots uses every sequence once


def _walk_to_first_run(proto, sid):
    proto.consent(sid)
    proto.instructions_done(sid)
    run, _ = proto.start_run(sid)  # familiarisation
    proto.complete_run(run.id, rmse=0.1, n_samples=25)


def test_full_protocol_order(db, study):
    subj = enrol(store=db, study=study, code="S1", age=30, gender="f")
    proto = study.protocol
    sid = subj.id
    with pytest.raises(ProtocolError):
        proto.start_run(sid)  # consent first
    _walk_to_first_run(proto, sid)
    kinds = []
    while True:
        cur = proto.current(sid)
        kinds.append(cur.kind)
        if cur.kind == "run":
            run, _ = proto.start_run(sid)
            proto.complete_run(run.id, rmse=0.2, n_samples=25)
        elif cur.kind == "questionnaire":
            with pytest.raises(ProtocolError, match="Q1"):
                proto.submit_questionnaire(sid, {"Q1": 11, "Q2": 1, "Q3": 1})
            row, created = proto.submit_questionnaire(sid, {"Q1": 5, "Q2": 6, "Q3": 7})
            assert created
            # the same submission again (a double click) adds nothing
            row2, created2 = proto.submit_questionnaire(sid, {"Q1": 5, "Q2": 6, "Q3": 7})
            assert not created2 and row2.id == row.id
        elif cur.kind == "final":
            proto.submit_final(sid, "thanks")
        else:
            break
    assert kinds == ["run", "run", "questionnaire"] * 3 + ["final", "done"]
    events = [e.kind for e in st.list_events(store=db, subject_id=sid)]
    assert events.count("run_started") == 7 and "finished" in events
    assert len(st.list_questionnaires(store=db, study_id=study.id)) == 3


def test_crash_resume_keeps_the_interrupted_run_and_repeats_it(db, study):
    subj = enrol(store=db, study=study, code="S2")
    sid = subj.id
    proto = study.protocol
    _walk_to_first_run(proto, sid)
    before = proto.current(sid)
    run, _ = proto.start_run(sid)
    db.conn.execute("INSERT INTO samples (run_id, k, t) VALUES (?, 0, 0.0)", (run.id,))
    # "crash": the server restarts and recovers
    assert st.interrupt_running_runs(store=db) == [run.id]
    r = st.get_run(store=db, run_id=run.id)
    assert r.status == "interrupted" and r.n_samples == 1
    after = proto.current(sid)
    assert after == before  # resumes at the start of the interrupted run
    run2, _ = proto.start_run(sid)
    assert run2.attempt == run.attempt + 1
    s2 = st.get_subject(store=db, subject_id=sid)
    assert s2.order == subj.order and s2.labels == subj.labels
    assert len(st.get_samples(store=db, run_id=run.id)) == 1  # kept


def test_restart_adds_rows_never_overwrites(db, study):
    subj = enrol(store=db, study=study, code="S3")
    sid = subj.id
    proto = study.protocol
    _walk_to_first_run(proto, sid)
    run, cur = proto.start_run(sid)
    proto.complete_run(run.id, rmse=0.3, n_samples=25)
    with pytest.raises(ProtocolError, match="reason"):
        proto.restart_run(sid, reason=" ")
    back = proto.restart_run(sid, reason="subject sneezed")
    assert back == cur
    old = st.get_run(store=db, run_id=run.id)
    assert old.status == "restarted" and old.rmse == 0.3 and old.reason == "subject sneezed"
    run2, _ = proto.start_run(sid)
    assert run2.id != run.id and run2.attempt == 2
    assert any(e.kind == "run_restart" for e in st.list_events(store=db, subject_id=sid))


def test_duplicate_subject_code_is_refused(db, study):
    enrol(store=db, study=study, code="S4")
    with pytest.raises(st.StoreError, match="already exists"):
        enrol(store=db, study=study, code="S4")
    with pytest.raises(ValueError, match="age"):
        enrol(store=db, study=study, code="S5", age=500)
