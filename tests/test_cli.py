import json
import subprocess
import sys

import pytest

from app.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                          text=True, timeout=600)


def test_design_writes_json(tmp_path, capsys):
    out = tmp_path / "d.json"
    assert main(["design", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("params", "nc", "fisc", "npdg", "cooperation", "lisc", "controllers",
                "timings_s", "library_versions"):
        assert key in d
    assert d["controllers"]["source"] == "designed"
    assert d["library_versions"]["numpy"]
    assert "K_LI" in capsys.readouterr().out


def test_design_with_v(tmp_path):
    out = tmp_path / "d.json"
    assert main(["design", "--v", "1.2", "--out", str(out)]) == 0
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
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_paper_json_rows(capsys):
    assert main(["paper", "--json", "--seeds", "3"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = {r["name"] for r in rows}
    for n in ("P_p", "Xi_a", "Xi_h", "K_NC", "K_FI", "K_nash_from_Q_a_FI", "LISC_closed_loop",
              "Q_p", "R_p", "noise_table"):
        assert n in names
    by = {r["name"]: r for r in rows}
    for n in ("P_p", "Xi_a", "Xi_h", "K_NC"):
        assert by[n]["status"] == "reproduced"
    assert by["K_nash_from_Q_a_FI"]["status"] == "erratum"
    assert by["P_p"]["max_abs_diff"] < 0.005
    for r in rows:
        assert set(r) == {"name", "published", "ours", "max_abs_diff", "status", "note"}
        assert r["status"] in ("reproduced", "erratum", "not-reproducible")


def test_npdg_noise_cli(capsys):
    assert main(["npdg-noise", "--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert "SNR" in out and "x0 per run" in out
    assert main(["npdg-noise", "--seeds", "1"]) == 2
