"""What the load benchmark reads of its servers besides their ticks, and what it prints
(bench/load.py)."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from bench import load

#: one level's result as ``run_level`` returns it, with what ``fmt`` prints
LEVEL = {"mode": "state", "sessions": 150, "workers": 1, "ticks": 1, "expected_ticks": 1,
         "missed": 0, "skipped": 0, "late_p50_ms": 0.3, "late_p99_ms": 2.0,
         "late_max_ms": 9.0, "i2s_p50_ms": 20.0, "i2s_p99_ms": 40.0, "server_cpu_pct": 50.0,
         "clients_cpu_pct": 40.0, "gc_window_count": 0, "gc_window_max_ms": 0.0,
         "gc_window_over_5ms": 0, "pass": True, "errors": []}

SPIN = "import time\nt = time.time() + 3\nwhile time.time() < t: pass\n"


@pytest.mark.skipif(not os.path.exists("/proc/self/schedstat"),
                    reason="the kernel keeps no scheduler statistics")
def test_core_wait_is_the_time_a_process_was_ready_but_had_no_core():
    # two spinning processes on one core: each is ready all the time and runs about half
    # of it (less if the suite's other processes share that core), so each waits for the
    # core at least about half of the time, and never longer than the time itself
    cpu = min(os.sched_getaffinity(0))
    procs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(2)]
    try:
        for p in procs:
            os.sched_setaffinity(p.pid, {cpu})
        time.sleep(0.3)
        w0 = [load.core_wait_seconds(p.pid) for p in procs]
        time.sleep(1.0)
        w1 = [load.core_wait_seconds(p.pid) for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    waited = [b - a for a, b in zip(w0, w1)]
    assert all(0.25 < w < 1.05 for w in waited), waited
    # alone on its cores, this process hardly waits
    a = load.core_wait_seconds(os.getpid())
    time.sleep(0.2)
    assert load.core_wait_seconds(os.getpid()) - a < 0.1
    assert load.core_wait_seconds(2 ** 22 + 12345) is None     # no such process


def test_a_level_s_line_says_how_long_the_loop_waited_for_a_core():
    r = {**LEVEL, "loop_core_wait_pct": 2.14}
    assert "loop waits for a core 2.1%" in load.fmt(r)
    assert "waits for a core" not in load.fmt({**r, "loop_core_wait_pct": None})


def test_the_load_bench_prints_each_window_s_host_speed_and_the_run_s_summary():
    r = {**LEVEL, "host_probe_p50_ms": 3.21, "host_slow_share": 0.75}
    assert "host probe p50 3.21 ms, slow 75 %" in load.fmt(r)
    # against the whole run's fastest sample: one window 2 of 3 slow, one none
    lines = load.host_lines([(r, np.array([1e-3, 2e-3, 2e-3])),
                             ({**r, "mode": "bare-orjson"}, np.array([1e-3, 1e-3]))], 1e-3)
    assert "fastest 1.00 ms" in lines[0] and "more than half slow (> 1.5 x fastest): 1 of 2" \
        in lines[0]
    assert "state 150 67 %" in lines[0] and "bare-orjson 150 0 %" in lines[0]
    assert load.host_lines([], None) == []


def test_a_recorded_drive_is_each_subject_s_own_closed_loop_axes(tmp_path):
    from bench.load_client import replay_axes
    path = load.record_drives(tmp_path / "axes.npy", subjects=2, seconds=2.0)
    table = np.load(path)
    assert table.shape == (2, 50, 2)
    # the subjects steer (not a table of zeros), within the axes' range, each their own way
    assert np.abs(table).max() > 0.01 and np.abs(table).max() <= 1.0
    assert not np.allclose(table[0], table[1])
    drives = replay_axes(str(path))
    assert drives[1][7] == tuple(np.round(table[1, 7], 4))
    np.save(tmp_path / "flat.npy", np.zeros((50, 2)))
    with pytest.raises(ValueError, match=r"replay: expected \(subjects, ticks, 2\)"):
        replay_axes(str(tmp_path / "flat.npy"))


@pytest.mark.e2e   # a real lisc server and the bench's client processes
def test_the_server_records_the_replayed_axes_of_each_session_s_own_drive(tmp_path,
                                                                          monkeypatch):
    import sqlite3
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))   # the level's folder too
    # two drives anyone can tell apart: one ramps its second axis, one holds both
    table = np.zeros((2, 50, 2))
    table[0, :, 0], table[0, :, 1] = 0.1234, np.arange(50) / 100
    table[1, :, 0], table[1, :, 1] = -0.5, 0.25
    np.save(tmp_path / "axes.npy", table)
    r = load.run_level("state", 2, 2.0, 1, replay=tmp_path / "axes.npy")
    assert r["subject"] == "replay" and r["sessions_running"] == 2 and not r["errors"]
    with sqlite3.connect(os.path.join(r["dir"], "lisc.db")) as c:
        rows = c.execute("SELECT s.code, r.kind, m.axis_0, m.axis_1 FROM samples m "
                         "JOIN runs r ON r.id = m.run_id JOIN subjects s ON s.id = r.subject_id"
                         " ORDER BY r.id, m.k").fetchall()
    axes = {(code, kind): [] for code, kind, _, _ in rows}
    for code, kind, a0, a1 in rows:
        axes[code, kind].append((a0, a1))
    # practice is driven with the hands at rest, as the closed-loop subject does
    assert set(axes["L0000", "familiarisation"]) == set(axes["L0001", "familiarisation"]) \
        == {(0.0, 0.0)}
    for run in (axes["L0000", "trial"], axes["L0001", "trial"]):
        # the run's first ticks come before its client has seen it running (a round trip;
        # 3 ticks on an idle machine, up to 12 allowed beside the suite's other tests)
        rest = next(k for k, a in enumerate(run) if a != (0.0, 0.0))
        assert rest <= 12 and len(run) - rest >= 40, (rest, len(run))
        del run[:rest]
    # then the drive's own axes, tick after tick (the server takes the latest input at each
    # of its ticks, so a value may repeat or be passed over, not many)
    ramp = {(0.1234, k / 100) for k in range(50)}
    assert set(axes["L0000", "trial"]) <= ramp and len(set(axes["L0000", "trial"])) >= 40
    assert set(axes["L0001", "trial"]) == {(-0.5, 0.25)}
