"""kill -9 mid-run: at most the last second of samples is lost, and the subject resumes."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from study import storage as st
from study.protocol.service import load_study


pytestmark = pytest.mark.e2e   # a real server process or a real browser


@pytest.mark.parametrize("run_for", [1.7, 2.9])
def test_kill_loses_at_most_one_second(tmp_path, run_for):
    db = str(tmp_path / "crash.db")
    child = subprocess.Popen([sys.executable, str(Path(__file__).with_name("crash_child.py")),
                              db], stdout=subprocess.PIPE, text=True,
                             cwd=str(Path(__file__).resolve().parents[2]))
    line = child.stdout.readline().split()
    assert line[0] == "START"
    t_start, run_id = float(line[1]), int(line[2])
    time.sleep(run_for)
    t_kill = time.time()
    os.kill(child.pid, signal.SIGKILL)
    child.wait(10)
    store = st.open_store(db)
    samples = st.get_samples(store=store, run_id=run_id)
    ks = samples[:, 0].astype(int)
    assert list(ks) == list(range(len(ks)))  # contiguous from the start: nothing in between lost
    # every tick due more than 1 s before the kill is in the database
    due_before = int((t_kill - 1.0 - t_start) / 0.04)
    assert len(ks) >= due_before > 0, (len(ks), due_before)
    # recovery marks the run interrupted; the subject resumes at that run, same plan
    assert st.interrupt_running_runs(store=store) == [run_id]
    subj = st.list_subjects(store=store, study_id=1)[0]
    study = load_study(store=store, study_id=1)
    assert study.protocol.current(subj.id).kind == "familiarisation"
    run2, _ = study.protocol.start_run(subj.id)
    assert run2.attempt == 2
    assert st.get_run(store=store, run_id=run_id).status == "interrupted"
