"""A run's life has one owner (issue 25 §2): the rule of its end (:func:`judge_end`), the
record of it (:func:`end_run`), and nothing else in the code base writes a run's end."""
import ast
import math
from pathlib import Path

import pytest

from study import storage as st
from study.protocol.runs import (Phase, RunQuality, RunStatus, StepKind, controller_of,
                                 end_run, judge_end, label_of, run_kind)
from tests.studies import subject_ready_to_drive
from study.protocol.steps import steps

ROOT = Path(__file__).resolve().parents[2]


def _judge(asked, **kw):
    args = dict(step_kind=StepKind.RUN, samples_done=False, n_samples=100, rmse=0.3,
                quality=RunQuality(), max_stale_fraction=0.02)
    args.update(kw)
    return judge_end(7, asked, **args)


def test_a_run_with_all_its_samples_is_complete_whatever_asked_to_end_it():
    for asked in (RunStatus.ABORTED, RunStatus.INTERRUPTED, RunStatus.RESTARTED, "aborted"):
        out = _judge(asked, samples_done=True, reason="stop")
        assert out.status == RunStatus.COMPLETE and out.reason is None and out.rmse == 0.3
    # cut short: the asked status, no RMSE kept
    out = _judge(RunStatus.ABORTED, reason="stop")
    assert (out.status, out.reason, out.rmse) == (RunStatus.ABORTED, "stop", None)


def test_too_much_stale_input_makes_a_trial_run_invalid_but_never_the_practice():
    q = RunQuality(stale_samples=3)                       # 3 % of 100 > 2 %
    out = _judge(RunStatus.COMPLETE, samples_done=True, quality=q)
    assert out.status == RunStatus.INVALID and "3 of 100" in out.reason
    assert out.rmse == 0.3                                # kept: the export shows it
    at_limit = _judge(RunStatus.COMPLETE, samples_done=True, quality=RunQuality(stale_samples=2))
    assert at_limit.status == RunStatus.COMPLETE
    practice = _judge(RunStatus.COMPLETE, samples_done=True, quality=q,
                      step_kind=StepKind.FAMILIARISATION)
    assert practice.status == RunStatus.COMPLETE
    assert _judge(RunStatus.COMPLETE, samples_done=True, rmse=math.nan).rmse is None
    # a run stopped before its first sample has no RMSE: None in, None recorded
    empty = _judge(RunStatus.ABORTED, samples_done=False, rmse=None, n_samples=0)
    assert empty.status == RunStatus.ABORTED and empty.rmse is None


def test_the_names_equal_their_stored_text_and_the_practice_rules_live_once():
    assert RunStatus.COMPLETE == "complete" and Phase.PAUSED == "paused"
    assert run_kind(StepKind.RUN) == "trial" and run_kind("familiarisation") == "familiarisation"
    with pytest.raises(ValueError, match="drives no run"):
        run_kind(StepKind.QUESTIONNAIRE)
    assert controller_of(None) == "NC" and controller_of("LISC") == "LISC"
    assert label_of(None, {"LISC": "Controller B"}) == "Practice"
    assert label_of("LISC", {"LISC": "Controller B"}) == "Controller B"


def test_end_run_records_the_outcome_and_advances_only_a_complete_run(tmp_path):
    store = st.open_store(str(tmp_path / "runs.db"))
    try:
        study, s = subject_ready_to_drive(store, code="P1", familiarisation_s=1.0, run_s=1.0)
        run, step = study.protocol.start_run(s.id)
        assert step.kind == StepKind.FAMILIARISATION and step.controller == "NC"
        cut = judge_end(run.id, RunStatus.INTERRUPTED, step_kind=step.kind, samples_done=False,
                        n_samples=5, rmse=0.2, quality=RunQuality(stale_samples=1),
                        max_stale_fraction=0.02, reason="crash")
        assert end_run(study.protocol, cut) is None
        row = st.get_run(store=store, run_id=run.id)
        assert (row.status, row.n_samples, row.stale_samples, row.rmse, row.reason) == \
            ("interrupted", 5, 1, None, "crash")
        assert st.get_subject(store=store, subject_id=s.id).step == 2     # still there
        run2, _ = study.protocol.start_run(s.id)
        done = judge_end(run2.id, RunStatus.COMPLETE, step_kind=step.kind, samples_done=True,
                         n_samples=25, rmse=0.25, quality=RunQuality(paused_s=1.5),
                         max_stale_fraction=0.02)
        nxt = end_run(study.protocol, done)
        assert nxt.kind == StepKind.RUN
        assert st.get_subject(store=store, subject_id=s.id).step == 3
        row = st.get_run(store=store, run_id=run2.id)
        assert (row.status, row.n_samples, row.rmse, row.paused_s) == ("complete", 25, 0.25, 1.5)
        with pytest.raises(ValueError, match="restart_run"):
            end_run(study.protocol, _judge(RunStatus.RESTARTED))
        assert [x.kind for x in steps(st.get_subject(store=store, subject_id=s.id))][:3] == \
            ["consent", "instructions", "familiarisation"]
    finally:
        store.close()


#: The only modules that may write a run's end (the store's functions themselves, the
#: protocol's restart and complete, and the one owner).
_OWNERS = {"study/storage/queries.py", "study/storage/__init__.py", "study/protocol/steps.py",
           "study/protocol/runs.py"}


def _writers_of_a_runs_end(root: Path) -> list:
    bad = []
    for pkg in ("app", "study", "bench"):
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel in _OWNERS:
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call):
                    f = node.func
                    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                    if name in ("finish_run", "complete_run", "_finish_run"):
                        bad.append(f"{rel}:{node.lineno} {name}")
    return bad


def test_nothing_but_the_owner_writes_a_runs_end(tmp_path):
    """The manager and the pilot used to call the store's finish_run and the protocol's
    complete_run themselves, each with its own copy of the stale-input rule."""
    assert _writers_of_a_runs_end(ROOT) == []
    # the check finds a planted second owner
    planted = tmp_path / "app"
    planted.mkdir()
    (planted / "x.py").write_text("def f(st, store):\n    st.finish_run(store=store, "
                                  "run_id=1, status='aborted')\n")
    (tmp_path / "study").mkdir()
    (tmp_path / "bench").mkdir()
    assert _writers_of_a_runs_end(tmp_path) == ["app/x.py:2 finish_run"]
