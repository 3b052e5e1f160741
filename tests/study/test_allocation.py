"""Allocation (issue 15 §2): permuted blocks of the 6 Williams sequences, a drop-out's
sequence reused, the course order counterbalanced, the balanced flag from actual counts,
the familiarisation's own course, one allocation path for serve and pilot."""

import numpy as np
import pytest

from controllers import published_controller_set
from controllers.model import PAPER_PARAMS
from study import storage as st
from study.protocol.allocation import allocate, balance, block_order
from study.protocol.config import StudyConfig
from study.simulation.pilot import run_pilot
from study.protocol.steps import ProtocolError, course, steps
from study.protocol.service import create_study, enrol, load_study


def test_every_complete_block_balances_positions_carryover_and_courses():
    for seed in (1, 2, 3):
        cfg = StudyConfig(seed=seed)
        for block in range(4):
            plans = [allocate(cfg, block * 6 + p, block * 6 + p) for p in range(6)]
            assert sorted(p[0] for p in plans) == list(range(6))   # each sequence once
            b = balance([p[1] for p in plans], cfg.conditions, [p[3] for p in plans])
            assert b["balanced"], b
            assert set(b["carryover"].values()) == {2}
            for c in cfg.conditions:
                assert b["positions"][c] == [2, 2, 2]
                assert set(b["course_orders"][c].values()) == {3}


def test_blocks_are_permuted_and_reproducible():
    orders = {tuple(block_order(1, b, 6)) for b in range(20)}
    assert len(orders) > 10                      # not the same order in every block
    assert block_order(1, 3, 6) == block_order(1, 3, 6)
    assert block_order(1, 3, 6) != block_order(2, 3, 6)


def test_sixteen_subjects_are_reported_unbalanced_from_the_counts():
    cfg = StudyConfig(seed=1)
    plans = [allocate(cfg, i, i) for i in range(16)]
    b = balance([p[1] for p in plans], cfg.conditions, [p[3] for p in plans])
    assert not b["balanced"] and not b["carryover_balanced"]
    assert sum(b["carryover"].values()) == 32
    # 18 = 3 whole blocks: balanced again
    plans = [allocate(cfg, i, i) for i in range(18)]
    assert balance([p[1] for p in plans], cfg.conditions, [p[3] for p in plans])["balanced"]


def test_a_drop_out_sequence_goes_to_the_next_subject(tmp_path):
    store = st.open_store(str(tmp_path / "a.db"))
    sid = create_study(store=store, config=StudyConfig(seed=4))
    study = load_study(store=store, study_id=sid)
    subs = [enrol(store=store, study=study, code=f"S{i}") for i in range(4)]
    assert [s.slot for s in subs] == [0, 1, 2, 3]
    gone = st.withdraw_subject(store=store, subject_id=subs[1].id, reason="felt unwell")
    assert gone.withdrawn_reason == "felt unwell"
    with pytest.raises(ProtocolError, match="withdrawn"):
        study.protocol.consent(subs[1].id) or study.protocol.start_run(subs[1].id)
    nxt = enrol(store=store, study=study, code="S4")
    assert nxt.slot == 1 and nxt.sequence_index == subs[1].sequence_index
    assert nxt.order == subs[1].order
    assert nxt.labels != subs[1].labels or nxt.idx != subs[1].idx
    assert enrol(store=store, study=study, code="S5").slot == 4
    with pytest.raises(st.StoreError, match="already withdrawn"):
        st.withdraw_subject(store=store, subject_id=subs[1].id, reason="again")
    kinds = [e.kind for e in st.list_events(store=store, subject_id=subs[1].id)]
    assert "subject_withdrawn" in kinds
    store.close()


def test_the_pilot_and_the_server_allocate_alike(tmp_path):
    cfg = StudyConfig(seed=0, run_s=2.0)
    res = run_pilot(6, published_controller_set(PAPER_PARAMS), PAPER_PARAMS, seed=0,
                    duration=2.0)
    store = st.open_store(str(tmp_path / "b.db"))
    sid = create_study(store=store, config=cfg)
    study = load_study(store=store, study_id=sid)
    for i in range(6):
        s = enrol(store=store, study=study, code=f"V{i}")
        runs = [r for r in res.runs if r.subject == i]
        served = [(st_.condition, st_.trajectory) for st_ in steps(s) if st_.kind == "run"]
        assert [(r.condition, r.trajectory) for r in runs] == served
        assert {r.condition: r.label for r in runs} == s.labels
    store.close()


def test_familiarisation_has_its_own_course():
    cfg = StudyConfig(familiarisation_s=250.0, run_s=100.0)
    fam = course("familiarisation", None, cfg, 1.25)
    trial = course("run", "step", cfg, 1.25)
    n = len(trial.r_m)
    assert fam.n_ticks == 6250
    # the first 100 s of practice are not the trial step course
    assert np.abs(fam.r_m[:n] - trial.r_m).max() > 0.3
    assert np.mean(np.isclose(fam.r_m[:n], trial.r_m, atol=0.05)) < 0.5
