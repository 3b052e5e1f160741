"""Faults against real server processes: kill -9 mid-run and restart, an unwritable
database, tab closed and reopened, the network cut (bounded in time)."""
import asyncio
import json
import sqlite3
import threading
import time

import pytest

from study import storage as st

from .conftest import SubjectSocket, TOKEN, Server, api, new_subject, wait_written
from .faults import kill_cycle


pytestmark = pytest.mark.e2e   # a real server process or a real browser
# `alone` below: a real-time figure, run on quiet cores (the Makefile's ALONE pass)


@pytest.mark.parametrize("kill_at_s", [0.9, 3.3])
def test_kill_9_mid_run_then_restart_resumes(tmp_path, kill_at_s):
    r = kill_cycle(tmp_path, kill_at_s)
    assert r["k_seen"] >= int(kill_at_s / 0.04)
    assert r["lost_beyond_last_second"] == 0, r
    assert r["in_db"] >= r["must_have"]
    assert r["checks"] == {k: True for k in r["checks"]}, r


def _health(srv):
    return api(srv.url, "/api/x/health")


@pytest.mark.alone   # a bystander's missed ticks
def test_locked_database_is_reported_buffered_and_flushed(tmp_path):
    """Another process holds the database's write lock for 12 s (longer than the writer's
    10 s busy timeout): the dashboard's health shows the error, the run keeps ticking with
    0 missed ticks, and every sample reaches the database once the lock is released."""
    srv = Server(tmp_path, viewer=False, study_text="familiarisation_s = 30.0\nrun_s = 30.0\n",
                 extra_args=["--state-every", "1"])
    try:
        sid, tok = new_subject(srv.url, "D1")

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                while True:
                    m = json.loads(await ws.recv())
                    if m["type"] == "state" and m["phase"] == "running" and m["t"] > 0.5:
                        break
                t0 = api(srv.url, "/api/x/ticks")
                lock = sqlite3.connect(str(srv.db), isolation_level=None, timeout=5)
                lock.execute("BEGIN EXCLUSIVE")
                errors, t_lock = [], time.time()
                while time.time() - t_lock < 12.0:
                    await ws.send('{"type": "input", "axes": [0.5, 0.5]}')
                    await asyncio.sleep(0.2)
                    h = await asyncio.to_thread(_health, srv)
                    if h["writer"]["error"]:
                        errors.append(h)
                lock.execute("ROLLBACK")
                lock.close()
                await asyncio.sleep(1.5)
                h_after = await asyncio.to_thread(_health, srv)
                t1 = api(srv.url, "/api/x/ticks")
                last = None
                while last is None or last["t"] < 14.0:
                    m = json.loads(await ws.recv())
                    if m["type"] == "state":
                        last = m
                return errors, h_after, t0, t1
        errors, h_after, t0, t1 = asyncio.run(go())
        assert errors, "the health endpoint never reported the locked database"
        assert "cannot write samples" in errors[-1]["writer"]["error"]
        assert "locked" in errors[-1]["writer"]["error"]
        assert errors[-1]["ok"] is False
        assert max(e["writer"]["pending_rows"] for e in errors) > 25 * 5  # buffered meanwhile
        assert h_after["ok"] and h_after["writer"]["error"] is None
        assert h_after["writer"]["dropped_rows"] == 0
        assert t1["missed"] - t0["missed"] == 0 and t1["skipped"] == t0["skipped"]
        assert t1["ticks"] - t0["ticks"] >= 25 * 12
        api(srv.url, f"/api/x/subjects/{sid}/abort", {"reason": "end of test"})
        store = st.open_store(str(srv.db))
        run = st.list_runs(store=store, subject_id=sid)[0]
        ks = st.get_samples(store=store, run_id=run.id)[:, 0].astype(int)
        store.close()
        assert list(ks) == list(range(len(ks))) and len(ks) == run.n_samples >= 25 * 14
    finally:
        srv.stop()


def test_tab_closed_and_reopened_and_network_cut(tmp_path):
    """Closing the tab (a clean close) and cutting the network (the TCP connection dropped
    without a close frame) both pause the run; each resume is in the audit log and flagged
    on the first sample after it."""
    srv = Server(tmp_path, viewer=False, study_text="familiarisation_s = 30.0\nrun_s = 30.0\n")
    try:
        sid, tok = new_subject(srv.url, "T1")
        url = f"ws://127.0.0.1:{srv.port}/ws/s/{tok}"

        async def until_running(ws, after_t=0.0):
            seen = []
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), 15))
                seen.append(m)
                if m["type"] == "state" and m["phase"] == "running" and m["t"] > after_t:
                    return seen

        async def go():
            ws = await SubjectSocket(url).__aenter__()
            await ws.send('{"type": "start"}')
            await until_running(ws, 0.5)
            await ws.close()                      # the tab is closed
            await asyncio.sleep(2.0)
            ws = await SubjectSocket(url).__aenter__()    # and opened again
            s1 = await until_running(ws, 0.0)
            await asyncio.sleep(1.0)
            ws.abort()                  # the network is cut: no close frame
            await asyncio.sleep(3.0)
            ws = await SubjectSocket(url).__aenter__()
            s2 = await until_running(ws, 0.0)
            await asyncio.sleep(0.5)
            await asyncio.to_thread(api, srv.url, f"/api/x/subjects/{sid}/abort",
                                    {"reason": "end of test"})
            await ws.close()
            return s1, s2
        s1, s2 = asyncio.run(go())
        for seen in (s1, s2):
            assert any(m.get("phase") == "countdown" for m in seen)
        wait_written(srv.url)
        store = st.open_store(str(srv.db))
        run = st.list_runs(store=store, subject_id=sid)[0]
        samples = st.get_samples(store=store, run_id=run.id)
        ev = st.list_events(store=store, subject_id=sid)
        store.close()
        paused = [e.detail for e in ev if e.kind == "run_paused"]
        resumed = [e for e in ev if e.kind == "run_resumed"]
        assert [p["reason"] for p in paused] == ["socket", "socket"]
        assert len(resumed) == 2
        # the pause is in the samples: the flag on the first tick after each resume, at the
        # tick where the pause began, and the clock did not run while paused
        flagged = samples[samples[:, 15] == 1.0, 0].astype(int).tolist()
        assert flagged == [p["k"] for p in paused]
        assert list(samples[:, 0].astype(int)) == list(range(len(samples)))
    finally:
        srv.stop()


# Last in the module: the browser fixture's sync Playwright keeps an event loop running in
# this thread, so asyncio.run() cannot be used by any test after it.
def test_dashboard_shows_the_database_error(tmp_path, browser):
    srv = Server(tmp_path, viewer=False, study_text="familiarisation_s = 60.0\nrun_s = 60.0\n")
    running, stop = threading.Event(), threading.Event()
    try:
        sid, tok = new_subject(srv.url, "D2")

        async def subject():  # a live run keeps rows flowing to the writer
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                while not stop.is_set():
                    try:
                        m = json.loads(await asyncio.wait_for(ws.recv(), 0.2))
                    except asyncio.TimeoutError:
                        continue
                    if m["type"] == "state" and m["phase"] == "running":
                        running.set()
        th = threading.Thread(target=lambda: asyncio.run(subject()), daemon=True)
        th.start()
        assert running.wait(20)
        page = browser.new_page()
        page.goto(f"{srv.url}/login?token={TOKEN}")
        page.wait_for_url("**/dashboard")
        page.wait_for_selector("#health.ok", timeout=10000)
        lock = sqlite3.connect(str(srv.db), isolation_level=None, timeout=5)
        lock.execute("BEGIN EXCLUSIVE")
        try:
            page.wait_for_selector("#health.bad", timeout=25000)
            text = page.text_content("#health")
            assert text.startswith("DATABASE ERROR") and "locked" in text, text
            page.screenshot(path=str(tmp_path / "dashboard-db-error.png"))
        finally:
            lock.execute("ROLLBACK")
            lock.close()
        page.wait_for_selector("#health.ok", timeout=25000)
        page.close()
        stop.set()
        th.join(10)
    finally:
        stop.set()
        srv.stop()
