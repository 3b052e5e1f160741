"""`lisc serve` refuses what cannot work with one line on stderr and exit code 2, before it
prints an address that would belong to nothing (issue 12)."""
import os
import socket
import subprocess
import sys

import pytest

from study import storage as st
from study.protocol.config import parse_config
from study.protocol.service import create_study

from .conftest import ROOT, TOKEN, free_port


pytestmark = pytest.mark.e2e   # a real server process or a real browser


def serve(*args, timeout=60):
    env = {**os.environ, "LISC_TOKEN": TOKEN}
    return subprocess.run([sys.executable, "-m", "app.cli", "serve", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def one_line(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "dashboard" not in r.stdout and "Traceback" not in r.stderr, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture
def listening():
    """A port something else listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_port_in_use(tmp_path, listening):
    line = one_line(serve("--port", str(listening), "--db", str(tmp_path / "a.db")))
    assert line == f"lisc: error: port {listening} is in use"


def test_viewer_port_in_use(tmp_path, listening):
    line = one_line(serve("--port", str(free_port()), "--viewer-port", str(listening),
                          "--db", str(tmp_path / "a.db")))
    assert line == f"lisc: error: --viewer-port: port {listening} is in use"


def test_missing_design_file(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text('controllers = "designs/nope.json"\n')
    line = one_line(serve("--port", str(free_port()), "--db", str(tmp_path / "a.db"),
                          "--study", str(study)))
    assert line.startswith(f"lisc: error: --study {study}: controllers: ") and "nope.json" in line


def test_db_parent_is_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    line = one_line(serve("--port", str(free_port()), "--db", str(tmp_path / "afile" / "l.db")))
    assert line == (f"lisc: error: --db: {tmp_path / 'afile'} is a file, not a folder; the "
                    "database goes in a folder (it is created if missing)")


def test_study_toml_must_match_the_database(tmp_path):
    db = tmp_path / "lisc.db"
    store = st.open_store(str(db))
    create_study(store=store, config=parse_config({"name": "first", "run_s": 50.0}))
    store.close()
    other = tmp_path / "other.toml"
    other.write_text('name = "second"\nrun_s = 60.0\n')
    line = one_line(serve("--port", str(free_port()), "--db", str(db), "--study", str(other)))
    assert line == (f"lisc: error: --study: {other} differs from the study already in {db} "
                    "(#1 'first'); use another --db for a new study, or add it from the "
                    "dashboard (New study)")
    # the same study as the one in the database is fine, and the server says which it is
    same = tmp_path / "same.toml"
    same.write_text('name = "first"\nrun_s = 50.0\n')
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port),
                          "--db", str(db), "--study", str(same), "--no-viewer"], cwd=ROOT,
                         env={**os.environ, "LISC_TOKEN": TOKEN}, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        first = p.stdout.readline().strip()
        assert first == f"lisc: --study {same} is study #1 'first' in {db}"
        assert "dashboard" in p.stdout.readline()
    finally:
        p.terminate()
        p.wait(10)
    store = st.open_store(str(db))
    assert len(st.list_studies(store=store)) == 1   # nothing was added
    store.close()


def test_pilot_drives_a_real_server(tmp_path):
    """`lisc pilot --server`: virtual subjects through the HTTP API and the websocket, every
    step of the protocol, each run complete in the server's own database."""
    from .conftest import Server
    srv = Server(tmp_path, viewer=False, study_text='familiarisation_s = 2.0\nrun_s = 2.0\n'
                 'trajectories = ["step"]\n')
    try:
        r = subprocess.run([sys.executable, "-m", "app.cli", "pilot", "--server", srv.url,
                            "--subjects", "2", "--json"], cwd=ROOT, capture_output=True,
                           text=True, timeout=300, env={**os.environ, "LISC_TOKEN": TOKEN})
        assert r.returncode == 0, (r.stdout, r.stderr)
        import json
        out = json.loads(r.stdout)
        assert out["errors"] == [] and len(out["subjects"]) == 2
        assert all(s["step"] == "done" and s["runs"] == 4 for s in out["subjects"])
    finally:
        srv.stop()
    store = st.open_store(str(srv.db))
    runs = st.list_runs(store=store, study_id=1)
    assert len([x for x in runs if x.status == "complete"]) == 8
    assert all(x.n_samples == 50 for x in runs if x.kind == "trial")
    assert len(st.list_questionnaires(store=store, study_id=1)) == 6
    store.close()
    # no token: one line
    r = subprocess.run([sys.executable, "-m", "app.cli", "pilot", "--server",
                        "http://127.0.0.1:9", "--subjects", "1"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60, env={k: v for k, v in os.environ.items()
                                                   if k != "LISC_TOKEN"})
    assert r.returncode == 2 and "LISC_TOKEN" in r.stderr
