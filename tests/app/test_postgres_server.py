"""``lisc serve --db postgresql://…`` as a real process (issue 23 §2): one server per
database (a second is refused, naming the first), a kill -9 mid-run loses at most the last
second and the restart resumes the subject with the run interrupted, and virtual subjects
through the server's HTTP API and websocket (``lisc pilot --server``) end in an analysis."""
import json
import os
import subprocess
import sys

import pytest

from study import storage as st

from .conftest import ROOT, TOKEN, Server, free_port
from .faults import kill_cycle

pytestmark = pytest.mark.e2e   # a real server process


def test_kill_9_on_postgresql_then_restart_resumes(tmp_path, pg_url):
    r = kill_cycle(tmp_path, 2.1, db=pg_url)
    assert r["k_seen"] >= int(2.1 / 0.04)
    assert r["lost_beyond_last_second"] == 0, r
    assert r["checks"] == {k: True for k in r["checks"]}, r


def test_one_server_per_database_and_a_pilot_through_it(tmp_path, pg_url):
    srv = Server(tmp_path, viewer=False, db=pg_url,
                 study_text="familiarisation_s = 1.0\nrun_s = 2.0\ntrajectories = [\"step\"]\n")
    try:
        second = subprocess.run(
            [sys.executable, "-m", "app.cli", "serve", "--db", pg_url, "--no-viewer",
             "--port", str(free_port())], cwd=ROOT, capture_output=True, text=True,
            timeout=60, env={**os.environ, "LISC_TOKEN": TOKEN})
        assert second.returncode == 2
        assert "is in use by another lisc server (backend pid" in second.stderr, second.stderr
        r = subprocess.run([sys.executable, "-m", "app.cli", "pilot", "--server", srv.url,
                            "--subjects", "3", "--json"], cwd=ROOT, capture_output=True,
                           text=True, timeout=300, env={**os.environ, "LISC_TOKEN": TOKEN})
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["errors"] == [] and len(out["subjects"]) == 3
        assert all(s["step"] == "done" and s["runs"] == 4 for s in out["subjects"])
    finally:
        srv.stop()
    store = st.open_store(pg_url)
    try:
        runs = st.list_runs(store=store, study_id=1)
        assert len(runs) >= 12 and all(r.status != "running" for r in runs)
        for run in runs:
            if run.status == "complete":
                assert len(st.get_samples(store=store, run_id=run.id)) == run.n_samples
    finally:
        store.close()
    out = subprocess.run([sys.executable, "-m", "app.cli", "analyze", "--db", pg_url,
                          "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["n"] == 3
