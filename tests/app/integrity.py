"""Data-integrity scenarios against real `lisc serve` processes (used by test_integrity.py,
which asserts, and bench/faults.py, which prints the figures): a silent input stall, two
servers on one database, the database file removed or replaced under the server, SIGTERM."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from study import storage as st

from .conftest import ROOT, TOKEN, Server, SubjectSocket, api, http, new_subject

DT = 0.04


async def until(ws, pred, timeout=15.0):
    """Frames until ``pred(msg)``; returns that message."""
    t_end = time.monotonic() + timeout
    while True:
        m = json.loads(await asyncio.wait_for(ws.recv(), max(0.01, t_end - time.monotonic())))
        if pred(m):
            return m


def running(after_t=0.0):
    return lambda m: m.get("type") == "state" and m["phase"] == "running" and m["t"] > after_t


def stall_case(tmp: Path, stall_s: float = 2.0) -> dict:
    """A subject's page stops sending (frozen, asleep, a network stall with no FIN or RST)
    for ``stall_s`` in the middle of a run. Returns when the pause was seen, the run's row
    and its events."""
    study = "familiarisation_s = 1.0\nrun_s = 6.0\n"
    srv = Server(tmp, viewer=False, study_text=study, extra_args=["--state-every", "1"])
    try:
        sid, tok = new_subject(srv.url, "ST1")

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}",
                                     axes=(0.2, 0.0)) as ws:
                await ws.send('{"type": "start"}')               # familiarisation
                await until(ws, lambda m: m["type"] == "step_changed")
                await ws.send('{"type": "start"}')               # the first trial run
                await until(ws, running(1.0))
                ws.silent = True
                t0 = time.monotonic()
                paused = await until(ws, lambda m: m.get("type") == "state" and
                                     m["phase"] == "paused")
                t_pause = time.monotonic() - t0
                rows = await asyncio.to_thread(api, srv.url, "/api/x/studies/1/subjects")
                dash = [r for r in rows if r["id"] == sid][0]["live"]
                await asyncio.sleep(max(0.0, stall_s - t_pause))
                ws.silent = False
                t1 = time.monotonic()
                await until(ws, running(paused["t"]))
                t_resume = time.monotonic() - t1
                await until(ws, lambda m: m["type"] == "step_changed", timeout=20)
                return {"t_pause_s": t_pause, "paused": paused, "dashboard": dash,
                        "t_resume_s": t_resume}
        out = asyncio.run(go())
    finally:
        srv.stop()
    store = st.open_store(str(srv.db))
    out["run"] = [r for r in st.list_runs(store=store, subject_id=sid) if r.kind == "trial"][0]
    out["events"] = st.list_events(store=store, run_id=out["run"].id)
    out["samples"] = st.get_samples(store=store, run_id=out["run"].id)
    store.close()
    return out


def serve_args(db: Path, port: int, study: Path) -> list:
    return [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--db", str(db),
            "--study", str(study), "--no-viewer", "--countdown", "1"]


def two_servers_case(tmp: Path) -> dict:
    """A second `lisc serve` on the database of a running one (refused, the first
    untouched), then kill -9 of the first and a restart (works)."""
    from .conftest import free_port
    srv = Server(tmp, viewer=False, study_text="familiarisation_s = 30.0\nrun_s = 30.0\n")
    out = {}
    try:
        sid, tok = new_subject(srv.url, "TW1")

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                await until(ws, running(0.5))
                t0 = time.monotonic()
                second = await asyncio.to_thread(
                    subprocess.run, serve_args(srv.db, free_port(), tmp / "study.toml"),
                    cwd=ROOT, capture_output=True, text=True, timeout=60,
                    env={**os.environ, "LISC_TOKEN": TOKEN})
                out["second_s"] = time.monotonic() - t0
                out["second_rc"], out["second_err"] = second.returncode, second.stderr
                out["second_out"] = second.stdout
                last = await until(ws, running(0.0))
                await asyncio.sleep(1.0)
                out["still_ticking"] = (await until(ws, running(0.0)))["t"] > last["t"]
        asyncio.run(go())
        out["first_alive"] = srv.proc.poll() is None
        store = st.open_store(str(srv.db))
        out["runs_after_second"] = st.list_runs(store=store, subject_id=sid)
        store.close()
        out["first_pid"] = srv.proc.pid
        os.kill(srv.proc.pid, signal.SIGKILL)
        srv.proc.wait(10)
        srv.log.close()
    except BaseException:
        srv.stop()
        raise
    t0 = time.monotonic()
    srv2 = Server(tmp, viewer=False, study_text="familiarisation_s = 30.0\nrun_s = 30.0\n",
                  db=srv.db)
    out["restart_s"] = time.monotonic() - t0
    try:
        out["restart_health"] = api(srv2.url, "/api/x/health")
        store = st.open_store(str(srv2.db))
        out["runs_after_restart"] = st.list_runs(store=store, subject_id=sid)
        store.close()
    finally:
        srv2.stop()
    return out


def lost_database_case(tmp: Path, how: str) -> dict:
    """The database file removed (``rm``) or replaced (``mv other.db lisc.db``) while a run
    records. Returns the detection time, what health, the subject's page and the dashboard
    said, the shutdown time, and what the rescue file holds."""
    srv = Server(tmp, viewer=False, study_text="familiarisation_s = 60.0\nrun_s = 60.0\n",
                 extra_args=["--state-every", "1"])
    out = {"how": how}
    try:
        sid, tok = new_subject(srv.url, "DB1")

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                await until(ws, running(2.0))
                if how == "removed":
                    os.unlink(srv.db)
                else:
                    other = tmp / "other.db"
                    s2 = st.open_store(str(other))
                    s2.close()
                    os.replace(other, srv.db)
                t0 = time.monotonic()
                health = None
                while time.monotonic() - t0 < 10:
                    health = await asyncio.to_thread(api, srv.url, "/api/x/health")
                    if not health["ok"]:
                        break
                    await asyncio.sleep(0.1)
                out["detect_s"] = time.monotonic() - t0
                out["health"] = health
                paused = await until(ws, lambda m: m.get("type") == "state" and
                                     m["phase"] == "paused", timeout=5)
                out["t_pause_s"] = time.monotonic() - t0
                out["paused_for"] = paused["paused_for"]
                out["last_t"] = paused["t"]
                out["add_subject"] = http(srv.url + "/api/x/studies/1/subjects", method="POST",
                                          data=b'{"code": "late"}', token=TOKEN)
                await asyncio.sleep(1.0)
                out["still_paused"] = (await asyncio.to_thread(
                    api, srv.url, "/api/x/studies/1/subjects"))[0]["live"]["phase"]
        asyncio.run(go())
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        out["rc"] = srv.proc.wait(10)
        out["sigterm_s"] = time.monotonic() - t0
        srv.log.close()
    except BaseException:
        srv.stop()
        raise
    out["log"] = (tmp / "server.log").read_text()
    rescued = sorted(tmp.glob("lisc.db.rescued-*.db"))
    out["rescued"] = [str(p) for p in rescued]
    if rescued:
        store = st.open_store(str(rescued[0]))
        runs = st.list_runs(store=store, subject_id=sid)
        out["runs"] = runs
        trial = [r for r in runs if r.kind == "familiarisation"][0]
        out["ks"] = st.get_samples(store=store, run_id=trial.id)[:, 0].astype(int).tolist()
        out["events"] = [e.kind for e in st.list_events(store=store, subject_id=sid)]
        store.close()
    return out


def sigterm_case(tmp: Path, *, viewer: bool) -> dict:
    """SIGTERM in the middle of a run: the time to exit, the exit code, the cut-off run's
    status and whether every tick the subject saw is in the database. With ``viewer``, a
    real viser client (headless Chromium on the viewer page, as the subject page's iframe)
    is connected throughout, so the run ticks with the 3D view on."""
    import threading
    srv = Server(tmp, viewer=viewer, study_text="familiarisation_s = 60.0\nrun_s = 60.0\n",
                 extra_args=["--state-every", "1"])
    out, seen, started = {}, {}, threading.Event()
    try:
        sid, tok = new_subject(srv.url, "SG1")

        async def subject():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                while True:
                    m = json.loads(await ws.recv())
                    if m["type"] == "viewer":
                        seen["key"] = m["key"]
                    if m["type"] == "state" and m["phase"] == "running":
                        seen["last"] = m
                        if m["t"] > 2.0:
                            started.set()

        def run_subject():
            try:
                asyncio.run(subject())
            except Exception:     # the server goes away under it
                pass
        th = threading.Thread(target=run_subject, daemon=True)
        th.start()
        if viewer:
            from playwright.sync_api import sync_playwright

            from .conftest import launch
            with sync_playwright() as p:
                b = launch(p)
                page = b.new_page(viewport={"width": 320, "height": 240})
                t_end = time.monotonic() + 20
                while "key" not in seen and time.monotonic() < t_end:
                    page.wait_for_timeout(50)
                page.goto(f"{srv.url}/viewer/?websocket=ws://127.0.0.1:{srv.port}"
                          f"/v/{seen['key']}")
                while not started.is_set() and time.monotonic() < t_end + 30:
                    page.wait_for_timeout(50)
                assert started.is_set(), "the run never started with the viewer connected"
                out.update(_terminate(srv))
                b.close()
        else:
            assert started.wait(30)
            out.update(_terminate(srv))
        th.join(5)
    except BaseException:
        srv.stop()
        raise
    last = seen["last"]
    store = st.open_store(str(srv.db))
    run = st.list_runs(store=store, subject_id=sid)[0]
    ks = st.get_samples(store=store, run_id=run.id)[:, 0].astype(int).tolist()
    store.close()
    out["run"] = run
    out["k_seen"] = int(round(last["t"] / DT))
    out["in_db"] = len(ks)
    out["contiguous"] = ks == list(range(len(ks)))
    out["lost"] = max(0, out["k_seen"] - len(ks))
    return out


def _terminate(srv) -> dict:
    t0 = time.monotonic()
    srv.proc.send_signal(signal.SIGTERM)
    rc = srv.proc.wait(15)
    out = {"rc": rc, "sigterm_s": time.monotonic() - t0}
    srv.log.close()
    return out


def sigterm_locked_case(tmp: Path) -> dict:
    """SIGTERM while another program holds the database's write lock: the time to exit, the
    exit code, and where the samples went (the database, and the ``.unsaved-`` file for the
    rows it would not take)."""
    import sqlite3
    srv = Server(tmp, viewer=False, study_text="familiarisation_s = 60.0\nrun_s = 60.0\n",
                 extra_args=["--state-every", "1"])
    try:
        sid, tok = new_subject(srv.url, "SL1")

        async def go():
            async with SubjectSocket(f"ws://127.0.0.1:{srv.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                await until(ws, running(1.0))
                lock = sqlite3.connect(str(srv.db), isolation_level=None, timeout=5)
                lock.execute("BEGIN EXCLUSIVE")
                last = await until(ws, running(3.0))
                t0 = time.monotonic()
                srv.proc.send_signal(signal.SIGTERM)
                rc = await asyncio.to_thread(srv.proc.wait, 20)
                dt = time.monotonic() - t0
                lock.execute("ROLLBACK")
                lock.close()
                return {"rc": rc, "sigterm_s": dt, "k_seen": int(round(last["t"] / DT))}
        out = asyncio.run(go())
        srv.log.close()
    except BaseException:
        srv.stop()
        raise
    store = st.open_store(str(srv.db))
    run = st.list_runs(store=store, subject_id=sid)[0]
    ks = st.get_samples(store=store, run_id=run.id)[:, 0].astype(int).tolist()
    store.close()
    unsaved = sorted(tmp.glob("lisc.db.unsaved-*.db"))
    more = []
    if unsaved:
        s2 = st.open_store(str(unsaved[0]))
        more = st.get_samples(store=s2, run_id=run.id)[:, 0].astype(int).tolist()
        s2.close()
    out.update(in_db=len(ks), in_unsaved=len(more), unsaved=[str(p) for p in unsaved],
               all_ticks=sorted(ks + more) == list(range(len(ks) + len(more))),
               lost=max(0, out["k_seen"] - len(ks) - len(more)), status=run.status,
               log=(tmp / "server.log").read_text())
    return out
