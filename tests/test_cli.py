import json

import numpy as np
import subprocess
import sys

import pytest

from app.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                          text=True, timeout=600)


def test_design_writes_json(tmp_path, capsys):
    """The default objective is the task design (issue 21 §1); a small design cohort keeps
    the test quick, and the JSON records the cohort, the integrator and the convergence."""
    out = tmp_path / "d.json"
    assert main(["design", "--out", str(out), "--cohort-size", "2", "--cohort-run-s", "30"]) == 0
    d = json.loads(out.read_text())
    for key in ("params", "nc", "fisc", "npdg", "cooperation", "lisc", "lisc_task",
                "controllers", "timings_s", "library_versions"):
        assert key in d
    assert d["controllers"]["source"] == "designed"
    assert d["library_versions"]["numpy"]
    assert d["lisc_objective"] == "task"
    t = d["lisc_task"]
    assert t["converged"] is True and t["update"] == "lag-free"
    assert t["cohort"] == {**t["cohort"], "size": 2, "seed": 2026, "duration_s": 30.0,
                           "courses": ["step", "v"]}
    assert max(t["radius_design_human"], t["radius_best_response"]) <= 0.995
    assert t["dv_ratio"] <= 1.01
    assert d["controllers"]["K_LI"] == t["K_LI"] and d["controllers"]["lisc_update"] == "lag-free"
    assert "objective task" in d["controllers"]["lisc_note"]
    text = capsys.readouterr().out
    assert "K_LI" in text and "4 LISC (task)" in text and "share kept" in text


def test_design_cohort_options_are_checked(tmp_path):
    r = run("design", "--cohort-size", "0", "--out", str(tmp_path / "o.json"))
    assert r.returncode == 2 and "--cohort-size" in r.stderr and "Traceback" not in r.stderr
    r = run("design", "--objective", "best", "--out", str(tmp_path / "o.json"))
    assert r.returncode == 2 and "--objective" in r.stderr


def test_design_with_v(tmp_path):
    out = tmp_path / "d.json"
    assert main(["design", "--objective", "mismatch", "--v", "1.2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["params"]["v"] == 1.2


@pytest.mark.parametrize("content,match", [
    ("{nope", "not valid JSON"),
    ('{"v": -1}', "VMParams.v"),
    ('{"v": 1.0, "wheelbase": 3}', "unknown field"),
    ('[1, 2]', "expected a JSON object"),
])
def test_bad_params_file_is_one_line(tmp_path, content, match):
    p = tmp_path / "p.json"
    p.write_text(content)
    r = run("design", "--params", str(p), "--out", str(tmp_path / "o.json"))
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("lisc: error")]
    assert len(lines) == 1 and match in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_missing_params_file():
    r = run("design", "--params", "/nonexistent/p.json")
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_paper_json_rows(capsys):
    assert main(["paper", "--json", "--seeds", "3"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = {r["name"] for r in rows}
    for n in ("P_p", "Xi_a", "Xi_h", "K_NC", "K_FI", "K_nash_from_Q_a_FI", "LISC_closed_loop",
              "LISC_vs_printed_K_FI", "K_a_from_printed_NPDG", "Xi_reconstruction",
              "Q_p", "R_p", "noise_table"):
        assert n in names
    by = {r["name"]: r for r in rows}
    # Fitted parameters or back-solved weights: consistent, not reproduced (issue 13 §3)
    for n in ("P_p", "Xi_a", "Xi_h", "K_NC"):
        assert by[n]["status"] == "consistent"
    assert "4 free parameters" in by["P_p"]["note"] and "back-solved" in by["K_NC"]["note"]
    assert by["LISC_closed_loop"]["status"] == "stable"
    assert by["K_nash_from_Q_a_FI"]["status"] == "erratum"
    assert by["P_p"]["max_abs_diff"] < 0.005
    # The published K_LI misses the printed K_FI's u_a by 81 % (tolerance 1 point)
    assert abs(by["LISC_vs_printed_K_FI"]["ours"]["relative_L2_mismatch_u_a"] - 0.81) < 0.01
    # Q_p, R_p: a normalised LMI output; the implied automation gain (issue 13 §3)
    assert by["Q_p"]["status"] == by["R_p"]["status"] == "consistent"
    np.testing.assert_allclose(by["K_a_from_printed_NPDG"]["ours"],
                               [1.377, -0.037, 0.861, 1.443], atol=1e-3)
    assert by["Xi_reconstruction"]["ours"]["printed"] > 1.0
    for r in rows:
        assert set(r) == {"name", "published", "ours", "max_abs_diff", "status", "note"}
        assert r["status"] in ("reproduced", "consistent", "stable", "erratum",
                               "not-reproducible")


def test_npdg_noise_cli(capsys):
    assert main(["npdg-noise", "--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert "SNR" in out and "x0 per run" in out
    assert main(["npdg-noise", "--seeds", "1"]) == 2


def test_design_runs_on_one_blas_thread_and_records_it(tmp_path):
    """Issue 13 §4: the numerics run under a one-thread BLAS limit; the JSON says so, with
    the LISC convergence, the Ξ method and the reconstruction errors."""
    out = tmp_path / "d.json"
    r = run("design", "--objective", "mismatch", "--out", str(out), "--xi", "least-squares")
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["blas"]["threads_limit"] == 1
    assert d["blas"]["libraries"] and all(b["num_threads"] == 1 for b in d["blas"]["libraries"])
    assert d["lisc"]["converged"] is True and d["lisc"]["rho"] == 1e-4
    assert d["lisc_objective"] == "mismatch" and d["lisc_task"] is None
    assert d["controllers"]["lisc_update"] == "lagged"
    assert d["cooperation"]["method"] == "least-squares"
    errs = d["cooperation"]["reconstruction_error"]
    assert errs["least-squares"] < errs["costate"] < errs["paper"]
    assert "reconstruction error" in r.stdout and "least-squares" in r.stdout


@pytest.mark.parametrize("cmd", ["analyze", "report", "export"])
def test_unknown_study_id_is_one_line(tmp_path, capsys, cmd):
    from study import storage as st
    from study.protocol.config import StudyConfig
    from study.protocol.service import create_study
    db = tmp_path / "a.db"
    store = st.open_store(str(db))
    create_study(store=store, config=StudyConfig())
    store.close()
    extra = [] if cmd == "analyze" else ["--out", str(tmp_path / "out")]
    assert main([cmd, "--db", str(db), "--study-id", "99", *extra]) == 2
    assert capsys.readouterr().err.strip() == "lisc: error: --study-id: no study 99"


@pytest.mark.parametrize("args,needle", [
    (["serve", "--prot"], "unrecognized arguments: --prot (see `lisc serve --help`)"),
    (["report", "--outt", "x"], "unrecognized arguments: --outt (see `lisc report --help`)"),
    (["report", "--db", "x"], "required: --out (see `lisc report --help`)"),
])
def test_argument_errors_name_the_command_and_the_flag(args, needle):
    """Issue 26 §8: an unknown flag was reported by `lisc` itself (see `lisc --help`), and
    next to a missing required one only the missing one was named."""
    r = run(*args)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("lisc: error")]
    assert len(lines) == 1 and needle in lines[0], r.stderr
