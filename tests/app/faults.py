"""Fault injection against a real `lisc serve` process (used by test_faults.py and
bench/faults.py): kill -9 mid-run and restart."""
from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import time
from pathlib import Path


from study import storage as st

from .conftest import Server, SubjectSocket, api, new_subject

DT = 0.04


async def _drive_until_kill(srv: Server, tok: str, kill_at_s: float) -> dict:
    """Practice run, then the first condition run; kill -9 the server once that run's
    clock passes ``kill_at_s``. Returns the last state seen before the kill."""
    url = f"ws://127.0.0.1:{srv.port}/ws/s/{tok}"
    last = during = None
    async with SubjectSocket(url, axes=(0.3, -0.2)) as ws:
        await ws.send('{"type": "start"}')
        practice_done = False
        while True:
            m = json.loads(await asyncio.wait_for(ws.recv(), 30))
            if m["type"] == "step_changed" and not practice_done:
                practice_done = True
                await ws.send('{"type": "start"}')
            elif m["type"] == "state" and practice_done and m["phase"] == "running":
                if during is None:  # what the subject's page shows during the run
                    during = await asyncio.to_thread(api, srv.url, f"/api/s/{tok}/state",
                                                     None, "")
                last = m
                if m["t"] >= kill_at_s:
                    os.kill(srv.proc.pid, signal.SIGKILL)
                    t_kill = time.time()
                    break
    srv.proc.wait(10)
    srv.log.close()
    return {"state": last, "t_kill": t_kill, "during": during}


def kill_cycle(tmp: Path, kill_at_s: float, code: str = "K1", db=None) -> dict:
    """One kill -9 and restart, on ``db`` (an SQLite file in ``tmp`` by default, or a
    PostgreSQL URL). Returns the figures and every check's outcome (no asserts: the test
    asserts them, the benchmark counts them)."""
    tmp.mkdir(parents=True, exist_ok=True)
    study = "familiarisation_s = 1.0\nrun_s = 30.0\n"
    srv = Server(tmp, viewer=False, study_text=study, extra_args=["--state-every", "1"],
                 db=db)
    try:
        sid, tok = new_subject(srv.url, code)
        store = st.open_store(str(srv.db))
        subj0 = st.get_subject(store=store, subject_id=sid)
        store.close()
        seen = asyncio.run(_drive_until_kill(srv, tok, kill_at_s))
    except BaseException:
        srv.stop()
        raise
    # The database as the kill left it (before any recovery).
    store = st.open_store(str(srv.db))
    run = [r for r in st.list_runs(store=store, subject_id=sid) if r.kind == "trial"][0]
    ks = st.get_samples(store=store, run_id=run.id)[:, 0].astype(int)
    store.close()
    k_seen = int(round(seen["state"]["t"] / DT))  # ticks done when the last state was sent
    must_have = max(0, k_seen - 25)                # every tick more than 1 s before the kill
    have = set(ks.tolist())
    lost = sum(1 for k in range(must_have) if k not in have)
    contiguous = list(ks) == list(range(len(ks)))
    # Restart on the same database: the run is interrupted, the subject resumes there.
    srv2 = Server(tmp, viewer=False, study_text=study, db=srv.db)
    try:
        after = api(srv2.url, f"/api/s/{tok}/state", token="")

        async def resume():
            async with SubjectSocket(f"ws://127.0.0.1:{srv2.port}/ws/s/{tok}") as ws:
                await ws.send('{"type": "start"}')
                while True:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 30))
                    if m["type"] == "state" and m["phase"] == "running":
                        return m
        resumed_state = asyncio.run(resume())
        store = st.open_store(str(srv2.db))
        runs = [r for r in st.list_runs(store=store, subject_id=sid) if r.kind == "trial"]
        subj1 = st.get_subject(store=store, subject_id=sid)
        events = [e.kind for e in st.list_events(store=store, subject_id=sid)]
        store.close()
    finally:
        srv2.stop()
    first, again = runs[0], runs[-1]
    checks = {
        "contiguous": contiguous,
        "interrupted": first.status == "interrupted" and "run_interrupted" in events,
        "same_step": [after[k] for k in ("step", "run", "label")] ==
                     [seen["during"][k] for k in ("step", "run", "label")] ==
                     [after["step"], 1, resumed_state["label"]],
        "same_plan": subj0.labels == subj1.labels and subj0.step <= subj1.step and
                     dataclasses.replace(subj0, step=0) == dataclasses.replace(subj1, step=0),
        "resumed_run": len(runs) == 2 and again.attempt == 2 and
                       again.step == first.step and again.condition == first.condition and
                       again.trajectory == first.trajectory,
    }
    return {"kill_at_s": kill_at_s, "k_seen": k_seen, "in_db": len(ks), "must_have": must_have,
            "lost_beyond_last_second": lost, "checks": checks,
            "resumed": all(checks.values())}
