"""Benchmark of the screening page's frame-rate probe (issue 24 §2). Prints figures; not a
timed test.

Run: .venv/bin/python bench/screening.py
For each window size, three frame rates in Chromium (headless, software WebGL here):
the screening probe of the study's own view (what the server judges), the probe of a WebGL
canvas (what a server started with --no-viewer falls back to, and what the probe was before
it showed the real view), and the subject page's own count during a familiarisation run
(the figure behind its "the view is slow" notice). A probe is useful when its figure is
the run's: a device it lets through must draw the run at the study's ``min_fps``.
"""
from __future__ import annotations

import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from study import storage as st
from tests.app.conftest import CHROMIUM, CHROMIUM_ARGS, Server, api

STUDY = ('familiarisation_s = 600.0\nrun_s = 10.0\n[enrolment]\nopen = true\n'
         'platform = "prolific"\n[enrolment.screening]\nmin_width = 200\nmin_height = 200\n'
         'min_fps = 0\n')
WINDOWS = ((1280, 900), (1024, 700), (640, 480))


def probe(b, srv, vp, pid) -> dict:
    """The screening page's figures for one window (read back from the audit log)."""
    path = api(srv.url, "/api/x/studies/1/join-link", {})["path"]
    ctx = b.new_context(viewport={"width": vp[0], "height": vp[1]})
    page = ctx.new_page()
    page.goto(f"{srv.url}{path}?PROLIFIC_PID={pid}")
    page.wait_for_selector("#screen-key:not(.hidden)", timeout=60000)
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("#consent.on", timeout=30000)
    ctx.close()
    store = st.open_store(str(srv.db))
    try:
        ev = st.list_events(store=store, study_id=1, kind="subject_screened_in")
    finally:
        store.close()
    return ev[-1].detail


def run_fps(b, srv, vp) -> float:
    """The subject page's own frame count (frames a second of the view's window, averaged
    over 8 s of a familiarisation run)."""
    link = api(srv.url, "/api/x/studies/1/subjects", {"code": f"R{vp[0]}x{vp[1]}"})["link"]
    ctx = b.new_context(viewport={"width": vp[0], "height": vp[1]})
    page = ctx.new_page()
    page.goto(srv.url + link)
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.click("#btn-start")
    t_end = time.time() + 30
    while not page.evaluate("live && live.phase === 'running'"):
        assert time.time() < t_end, "the run never started"
        page.wait_for_timeout(50)
    page.wait_for_timeout(3000)   # the view's scene is built
    seen = []
    for _ in range(4):
        page.wait_for_timeout(2000)
        seen.append(page.evaluate("fps"))
    ctx.close()
    return sum(seen) / len(seen)


def main():
    from playwright.sync_api import sync_playwright
    rows = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        view = Server(Path(tempfile.mkdtemp()), study_text=STUDY)
        bare = Server(Path(tempfile.mkdtemp()), study_text=STUDY, viewer=False)
        try:
            for i, vp in enumerate(WINDOWS):
                v = probe(b, view, vp, f"V{i}")
                c = probe(b, bare, vp, f"C{i}")
                assert v["probe"] == "view" and c["probe"] == "canvas", (v, c)
                rows.append((vp, v["fps"], c["fps"], run_fps(b, view, vp)))
        finally:
            view.stop()
            bare.stop()
            b.close()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; Chromium headless, "
          "software WebGL (SwiftShader), loopback")
    print("| window | probe of the study's view | probe of a WebGL canvas | "
          "the subject page during a run |")
    print("|---|---|---|---|")
    for (w, h), v, c, r in rows:
        print(f"| {w} × {h} | {v:.1f} fps | {c:.1f} fps | {r:.1f} fps |")


if __name__ == "__main__":
    main()
