import json
import subprocess
import sys

from app.cli import main

import pytest

pytestmark = pytest.mark.e2e   # a real server process or a real browser


def test_simulate_writes_csv_and_plot(tmp_path, capsys):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    assert main(["simulate", "--condition", "LISC", "--trajectory", "v", "--duration", "20",
                 "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "RMSE d_m" in text
    lines = out.read_text().splitlines()
    assert lines[0].startswith("k,t,s,d_m") and len(lines) == 501
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000


def test_simulate_with_design_file(tmp_path, capsys):
    d = tmp_path / "d.json"
    assert main(["design", "--objective", "mismatch", "--out", str(d)]) == 0
    assert main(["simulate", "--condition", "FISC", "--trajectory", "step", "--duration", "5",
                 "--design", str(d)]) == 0
    assert "designed controllers" in capsys.readouterr().out


def test_bad_options_are_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"controllers": {"source": "designed"}}')
    for args, needle in ((["--condition", "XX", "--trajectory", "step"], "invalid choice"),
                         (["--condition", "NC", "--trajectory", "step", "--design",
                           str(tmp_path / "none.json")], "not found"),
                         (["--condition", "NC", "--trajectory", "step", "--design", str(bad)],
                          "missing field")):
        r = subprocess.run([sys.executable, "-m", "app.cli", "simulate", *args],
                           capture_output=True, text=True)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_pilot_json(tmp_path, capsys):
    assert main(["pilot", "--subjects", "2", "--duration", "10", "--json",
                 "--out", str(tmp_path / "p")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_subjects"] == 2 and set(d["conditions"]) == {"NC", "FISC", "LISC"}
    assert set(d["conditions"]["NC"]) == {"rmse_mean", "rmse_sd"} and d["elapsed_s"] > 0
    assert (tmp_path / "p" / "runs.csv").read_text().count("\n") == 13
