"""Why input looks stale under load (issue 26 §10). Prints figures; not a timed test.

Run: .venv/bin/python bench/stale_input.py [--busy 3] [--run-s 60] [--sessions 1]

A real server with the 3D view and a subject page in Debian's Chromium. The page holds a key
for the whole drive, so its socket worker sends axes 30 times a second. Beside them,
``--busy`` processes load both cores (3 busy loops, Chromium and the server: load ≈ 5, as in
the issue's report). Afterwards every stale sample is classified from the samples table:

* its tick was late by more than the stale limit (0.2 s): the server's event loop was
  stalled, so the input that the page had sent sat unread in the socket. The server's clock
  judged it, and the page was not at fault;
* its tick was on time: no input had arrived for 0.2 s, so the page or the network was late.

It prints the run's input pauses (audit events) too. Compare runs before and after a change,
with the same arguments.

Read the lateness split with care. After a stall longer than three ticks the scheduler
re-anchors, and the tick's lateness is then measured from the new anchor: a tick right after
a long stall reads "on time". The A/B below is the evidence.

Measured (2-core Xeon VM, 2026-12-18, 3 busy loops, one 60 s drive with the view): before
the tick groups let the socket readers run after a stall (app/live/ticks.py), 20 and 18
stale samples, and one input pause with its 3 s countdown; after, 0 and 4 stale samples and
no pause, at the same load (200–224 missed ticks). The stale input came mostly from the
server's clock, not from the page.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.app.conftest import CHROMIUM, CHROMIUM_ARGS, Server, api, server_priority


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=3)
    ap.add_argument("--run-s", type=float, default=60.0)
    ap.add_argument("--sessions", type=int, default=1)
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from study import storage as st
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"lisc-stale-{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    srv = Server(tmp, study_text=f"familiarisation_s = {a.run_s}\nrun_s = 5.0\n"
                                 "max_stale_fraction = 1.0\n")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             preexec_fn=server_priority) for _ in range(a.busy)]
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            pages = []
            for i in range(a.sessions):
                s = api(srv.url, "/api/x/studies/1/subjects", {"code": f"L{i}"})
                page = b.new_context(viewport={"width": 1280, "height": 900}).new_page()
                page.goto(srv.url + s["link"])
                page.click("#btn-consent")
                page.click("#btn-instructions")
                page.wait_for_selector("#run.on")
                pages.append(page)
            for page in pages:
                deadline = time.time() + 60
                while page.evaluate("document.getElementById('btn-start').disabled"):
                    assert time.time() < deadline, "Start stayed disabled"
                    time.sleep(0.2)
                page.click("#btn-start")
                page.keyboard.down("ArrowRight")
            t_end = time.time() + a.run_s + 40
            while time.time() < t_end:
                if all(pg.evaluate("live === null && view && view.step !== 'familiarisation'")
                       for pg in pages):
                    break
                time.sleep(1.0)
            b.close()
    finally:
        for q in busy:
            q.kill()
        srv.stop()
    store = st.open_store(str(srv.db))
    runs = [r for r in st.list_runs(store=store) if r.kind == "familiarisation"]
    cols = list(st.SAMPLE_COLUMNS)
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()};"
          f" {a.busy} busy processes, {a.sessions} session(s) with the 3D view, "
          f"{a.run_s:g} s drives")
    for r in runs:
        x = st.get_samples(store=store, run_id=r.id)
        stale = x[:, cols.index("stale")] > 0
        late = x[:, cols.index("lateness")]
        ev = [e for e in st.list_events(store=store, subject_id=r.subject_id)
              if e.kind == "run_paused" and e.run_id == r.id]
        reasons = [e.detail.get("reason") for e in ev]
        print(f"run {r.id} ({r.status}, {len(x)} samples): stale {int(stale.sum())}; of them "
              f"with the tick late > 0.2 s {int((stale & (late > 0.2)).sum())}, > 0.1 s "
              f"{int((stale & (late > 0.1)).sum())}, on time (< 0.04 s) "
              f"{int((stale & (late < 0.04)).sum())}; lateness p99 "
              f"{1000 * np.percentile(late, 99):.1f} ms, max {1000 * late.max():.0f} ms; "
              f"missed ticks {r.missed_ticks}; pauses {reasons}")
    store.close()


if __name__ == "__main__":
    main()
