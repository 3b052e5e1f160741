"""The tables the analysis, the export and the report share (pandas over the store)."""
from types import SimpleNamespace

import numpy as np

from study import storage as st
from study.analysis.tables import counted_runs

from .test_store_integrity import _v1_database


def _run(id, subject_id, condition, trajectory, attempt, status="complete", kind="trial"):
    return SimpleNamespace(id=id, subject_id=subject_id, condition=condition,
                           trajectory=trajectory, attempt=attempt, status=status, kind=kind)


def test_counted_runs_are_the_latest_complete_trial_attempt_of_each_group():
    runs = [_run(1, 1, "NC", "step", 1), _run(2, 1, "NC", "step", 2, status="aborted"),
            _run(3, 1, "NC", "step", 3), _run(4, 1, "NC", "sine", 1),
            _run(5, 1, None, "step", 1, kind="familiarisation"),
            _run(6, 2, "FISC", "step", 2), _run(7, 2, "FISC", "step", 1),
            _run(8, 2, "LISC", "step", 1, status="aborted")]
    assert counted_runs(runs) == {3, 4, 6}
    assert counted_runs(runs[4:5]) == set() and counted_runs([]) == set()


def test_samples_frame_holds_what_get_samples_holds(tmp_path):
    db = tmp_path / "v1.db"
    _v1_database(db)
    store = st.open_store(str(db))
    try:
        df = st.samples_frame(store=store, run_id=7)
        arr = st.get_samples(store=store, run_id=7)
        assert list(df.columns) == list(st.SAMPLE_COLUMNS)
        assert df["k"].dtype.kind == "i" and list(df["k"]) == [0, 1]
        np.testing.assert_array_equal(df.to_numpy(dtype=float), arr)
        assert st.samples_frame(store=store, run_id=999).empty
    finally:
        store.close()
