"""Live-run data integrity against real server processes (issue 10): no complete run lost
to a race under load, silent input paused, one server per database, a vanished database
noticed and saved, the event loop never waiting on SQLite, a bounded shutdown."""
import asyncio
import re
import subprocess
import sys
import time

import pytest

from study import storage as st

from .conftest import Server, SubjectSocket, api, http, new_subject
from .integrity import (lost_database_case, running, sigterm_case, sigterm_locked_case,
                        stall_case, two_servers_case, until)

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # real server processes
# `alone` below: a real-time figure, run on quiet cores (the Makefile's ALONE pass)


def _busy_processes(n=2):
    """Busy loops at the server's own priority (conftest.SERVER_NICE): they compete with it
    for both cores as equals."""
    from .conftest import server_priority
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             preexec_fn=server_priority) for _ in range(n)]


@pytest.mark.alone   # it loads both cores itself
def test_many_short_runs_under_load_are_all_complete(tmp_path):
    """8 subjects × 7 runs of 2 s (56 runs) through the real server while two busy processes
    load both cores: every run that has all its samples is complete, none is interrupted,
    and each subject's step advanced exactly once per run."""
    study = ("familiarisation_s = 2.0\nrun_s = 2.0\nmax_stale_fraction = 1.0\n")
    srv = Server(tmp_path, viewer=False, study_text=study, extra_args=["--countdown", "0.2"])
    busy = _busy_processes()
    try:
        subjects = [new_subject(srv.url, f"L{i}") for i in range(8)]

        async def one(tok):
            n_runs = 0
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}",
                                     axes=(0.2, -0.1)) as ws:
                while True:
                    state = await asyncio.to_thread(api, srv.url, f"/api/s/{tok}/state",
                                                    None, "")
                    if state["step"] in ("run", "familiarisation"):
                        await ws.send('{"type": "start"}')
                        await until(ws, lambda m: m["type"] == "step_changed", timeout=60)
                        n_runs += 1
                    elif state["step"] == "questionnaire":
                        await asyncio.to_thread(api, srv.url, f"/api/s/{tok}/questionnaire",
                                                {"answers": {"Q1": 5, "Q2": 6, "Q3": 7}}, "")
                    elif state["step"] == "final":
                        await asyncio.to_thread(api, srv.url, f"/api/s/{tok}/final",
                                                {"notes": ""}, "")
                    else:
                        return n_runs

        async def all_():
            return await asyncio.gather(*(one(tok) for _, tok in subjects))
        counts = asyncio.run(all_())
    finally:
        for p in busy:
            p.kill()
        srv.stop()
    store = st.open_store(str(srv.db))
    runs = st.list_runs(store=store)
    events = st.list_events(store=store)
    store.close()
    assert counts == [7] * 8
    full = [r for r in runs if r.n_samples == 50]
    assert len(runs) >= 56 and len(full) >= 56
    assert all(r.status == "complete" for r in full), [
        (r.id, r.status, r.reason) for r in full if r.status != "complete"]
    assert not [r for r in runs if r.status == "interrupted"]
    assert not [e for e in events if e.kind == "run_crashed"]
    done = [e.detail for e in events if e.kind == "run_done"]
    assert sorted(d["run_id"] for d in done) == sorted(r.id for r in full)
    for sid, _ in subjects:
        steps = [(d["from"], d["to"]) for e, d in zip(
            [e for e in events if e.kind == "run_done"], done) if e.subject_id == sid]
        assert len(steps) == 7 and len(set(steps)) == 7 and all(b == a + 1 for a, b in steps)


@pytest.mark.alone   # the pause within 1 s, the stale ticks counted
def test_silent_input_stall_pauses_the_run(tmp_path):
    r = stall_case(tmp_path, stall_s=2.0)
    # the page fell silent: the run paused within the timeout (0.5 s) plus a tick or two
    assert r["t_pause_s"] < 1.0, r["t_pause_s"]
    assert r["paused"]["paused_for"] == ["input"]
    assert r["dashboard"]["paused_for"] == ["input"]      # the dashboard shows the reason
    paused = [e.detail for e in r["events"] if e.kind == "run_paused"]
    assert [p["reason"] for p in paused] == ["input"]
    run = r["run"]
    # ≈ 7 ticks had stale input (0.2 s → 0.5 s) out of 150: over 2 %, so the run is invalid
    assert 3 <= run.stale_samples <= 12, run
    assert run.status == "invalid" and "stale input" in run.reason
    assert 1.0 <= run.paused_s <= 3.0
    assert run.n_samples == 150 and len(r["samples"]) == 150
    assert int(r["samples"][:, 14].sum()) == run.stale_samples


def test_two_servers_on_one_database(tmp_path):
    r = two_servers_case(tmp_path)
    assert r["second_rc"] == 2, r
    lines = [ln for ln in r["second_err"].splitlines() if ln.strip()]
    assert len(lines) == 1, r["second_err"]
    assert re.fullmatch(r"lisc: error: database .*lisc\.db is in use by another lisc server "
                        rf"\(pid {r['first_pid']}\)", lines[0]), lines[0]
    assert "dashboard" not in r["second_out"]          # no address that belongs to nothing
    assert r["second_s"] < 10
    assert r["first_alive"] and r["still_ticking"]
    assert [x.status for x in r["runs_after_second"]] == ["running"]  # untouched
    # after kill -9 the lock is gone with the process: the restart works and recovers
    assert r["restart_health"]["ok"]
    assert [x.status for x in r["runs_after_restart"]] == ["interrupted"]


@pytest.mark.parametrize("how", ["removed", "replaced"])
def test_database_file_removed_or_replaced(tmp_path, how):
    r = lost_database_case(tmp_path, how)
    assert r["detect_s"] < 5.0, r["detect_s"]
    err = r["health"]["writer"]["error"]
    assert not r["health"]["ok"] and r["health"]["writer"]["fatal"]
    assert err.startswith("the database file was removed or replaced"), err
    assert r["rescued"] and r["rescued"][0] in err                # the error names the file
    assert "database" in r["paused_for"] and r["t_pause_s"] < 5.0
    assert r["still_paused"] == "paused"
    assert r["add_subject"][0] == 503                             # no new subjects
    assert r["rc"] == 0 and r["sigterm_s"] < 2.0, (r["rc"], r["sigterm_s"])
    # nothing lost: the rescue file has every tick the subject saw, in order, and the run's
    # end (interrupted by the shutdown) with its audit trail
    ks = r["ks"]
    assert ks == list(range(len(ks))) and len(ks) >= int(round(r["last_t"] / 0.04))
    fam = [x for x in r["runs"] if x.kind == "familiarisation"][0]
    assert fam.status == "interrupted" and fam.n_samples == len(ks)
    assert "run_paused" in r["events"] and "run_interrupted" in r["events"]


@pytest.mark.alone   # a bystander's missed ticks
def test_the_loop_never_waits_on_a_locked_database(tmp_path):
    """Another process holds the write lock for 12 s while the experimenter restarts one
    subject's run and another subject loads their page: a third subject's run misses 0
    ticks."""
    srv = Server(tmp_path, viewer=False, study_text="familiarisation_s = 60.0\nrun_s = 60.0\n")
    try:
        by_sid, by_tok = new_subject(srv.url, "B1")
        rs_sid, rs_tok = new_subject(srv.url, "R1")
        _, ld_tok = new_subject(srv.url, "P1")
        out = {}

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{by_tok}") as b, \
                    SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{rs_tok}") as r:
                await b.send('{"type": "start"}')
                await r.send('{"type": "start"}')
                await until(b, running(0.5))
                await until(r, running(0.5))
                t0 = await asyncio.to_thread(api, srv.url, "/api/x/ticks")
                lock = await asyncio.to_thread(_lock_in_other_process, srv.db, 12.0)
                t_lock = time.monotonic()
                restart = asyncio.to_thread(http, f"{srv.url}/api/x/subjects/{rs_sid}/restart",
                                            method="POST", data=b'{"reason": "test"}',
                                            token="test-experimenter-token-0123456789",
                                            timeout=40)
                page = asyncio.to_thread(http, f"{srv.url}/s/{ld_tok}", timeout=40)
                state = asyncio.to_thread(http, f"{srv.url}/api/s/{ld_tok}/state", timeout=40)
                out["restart"], out["page"], out["state"] = await asyncio.gather(
                    restart, page, state)
                while time.monotonic() - t_lock < 12.5:
                    await asyncio.sleep(0.25)
                lock.wait(10)
                t1 = await asyncio.to_thread(api, srv.url, "/api/x/ticks")
                out["ticks"] = t1["ticks"] - t0["ticks"]
                out["missed"] = t1["missed"] - t0["missed"]
                out["skipped"] = t1["skipped"] - t0["skipped"]
                out["snap"] = {k: t1[k] for k in ("max_lateness_s", "gc_max_s",
                                                   "gc_max_by_gen_s")}
        asyncio.run(go())
    finally:
        srv.stop()
    assert out["ticks"] >= 25 * 12, out
    # Target: 0 missed ticks, met in every run of this test alone and in its file; once in
    # six full `make test` runs the bystander missed 1 of 315 (one stall of the loaded
    # machine). The old routes stood the loop still for seconds (26 ticks in these 12 s):
    # the check allows one such tick and no stall over 250 ms.
    assert out["missed"] <= 1 and out["skipped"] == 0, out
    assert out["snap"]["max_lateness_s"] < 0.25, out
    assert out["page"][0] == 200
    # the restart could not be written while the lock was held: a clear 503, or done once
    # the lock went; never a 500
    assert out["restart"][0] in (200, 503), out["restart"]


def _lock_in_other_process(db, hold_s: float):
    code = (f"import sqlite3, time, sys\nc = sqlite3.connect({str(db)!r}, isolation_level=None)"
            f"\nc.execute('BEGIN EXCLUSIVE')\nprint('locked', flush=True)\n"
            f"time.sleep({hold_s})\nc.execute('ROLLBACK')\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


@pytest.mark.parametrize("viewer", [False, True])
@pytest.mark.alone   # the exit within 1 s
def test_sigterm_is_quick_and_loses_nothing(tmp_path, viewer):
    r = sigterm_case(tmp_path, viewer=viewer)
    assert r["rc"] == 0, r
    assert r["sigterm_s"] <= 1.0, r["sigterm_s"]
    assert r["run"].status == "interrupted", r["run"]
    assert r["contiguous"] and r["lost"] == 0, r
    assert r["run"].n_samples == r["in_db"]


@pytest.mark.alone   # the exit within 2 s
def test_sigterm_with_the_database_locked_is_bounded_and_keeps_the_rows(tmp_path):
    """Another program holds the write lock when SIGTERM comes: the server still exits
    within 2 s with code 0; the rows the database would not take are in a file of their own
    (named in the log), so every tick the subject saw is somewhere."""
    r = sigterm_locked_case(tmp_path)
    assert r["rc"] == 0 and r["sigterm_s"] < 2.0, r
    assert r["unsaved"] and r["unsaved"][0] in r["log"]
    assert r["all_ticks"] and r["lost"] == 0, r
    assert r["status"] == "running"   # its end could not be written: the next start marks it
