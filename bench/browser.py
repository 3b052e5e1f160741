"""Benchmark of the subject page in Chromium (issue 5). Prints figures; not a timed test.

Run: .venv/bin/python bench/browser.py [--trials 30]
Measures, on loopback: key press → the tip moving in the rendered view (keydown in the page
→ the viser message that moves the tip arrives in the view → the next frame that draws),
target p95 < 80 ms (two ticks); and the view's rendered frame rate. Twice: at 1280 × 900
(the view at the browser's own resolution) and at 480 × 320 with ``?dpr=0.5`` (the view
rendered at half resolution: what a slow machine without a GPU can draw at ≥ 20 fps). Also
the time from Start to the page showing the run, and the page's longest main-thread stall
in it (the view loads and builds its scene then: issue 16 found a 6-8 s stall, longer than a
short run, from viser's image-based lighting).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.app.conftest import CHROMIUM, CHROMIUM_ARGS, TOKEN, Server

# Runs in every frame: time stamps of keydowns, of viser batches that move /tip, and of
# animation frames in which WebGL drew something.
INIT = r"""
(() => {
  const T = () => performance.timeOrigin + performance.now();
  window.__keys = []; window.__tip = []; window.__draws = [];
  // the longest the page's main thread went without running a 20 ms timer
  window.__stall = 0; let last = performance.now();
  setInterval(() => { const n = performance.now(); window.__stall = Math.max(window.__stall, n - last); last = n; }, 20);
  addEventListener("keydown", (e) => { if (!e.repeat) window.__keys.push(T()); }, true);
  let drew = false;
  for (const C of [self.WebGLRenderingContext, self.WebGL2RenderingContext]) {
    if (!C) continue;
    for (const f of ["drawElements", "drawArrays"]) {
      const o = C.prototype[f];
      C.prototype[f] = function (...a) { drew = true; return o.apply(this, a); };
    }
  }
  const loop = () => { if (drew) { window.__draws.push(T()); drew = false; } requestAnimationFrame(loop); };
  requestAnimationFrame(loop);
  const W = self.Worker;
  self.Worker = function (u, o) {
    const w = new W(u, o);
    w.addEventListener("message", (e) => {
      const d = e.data;
      if (d && d.type === "message_batch") {
        for (const m of d.messages || []) {
          if (m && typeof m.name === "string" && m.name.endsWith("/tip") && m.type === "SetPositionMessage") window.__tip.push([T(), m.position[1]]);
        }
      }
    });
    return w;
  };
})();
"""


def api(url, body=None):
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {TOKEN}",
                                          "Content-Type": "application/json"},
                                 method="POST" if body is not None else "GET")
    return json.loads(urllib.request.urlopen(req).read())


def measure(b, srv, trials: int, viewport: tuple, query: str) -> dict:
    link = api(f"{srv.url}/api/x/studies/1/subjects",
               {"code": f"B{viewport[0]}x{viewport[1]}{query.replace('?', '').replace('=', '')}"}
               )["link"]
    ctx = b.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    ctx.add_init_script(INIT)
    page = ctx.new_page()
    page.goto(srv.url + link + query)
    page.click("#btn-consent")
    page.click("#btn-instructions")
    page.evaluate("window.__stall = 0")
    t_start = time.time()
    page.click("#btn-start")
    t_end = time.time() + 30   # wait_for_function's eval is blocked by the CSP
    while not page.evaluate("live && live.phase === 'running'"):
        assert time.time() < t_end, "the run never started"
        page.wait_for_timeout(50)
    shown = time.time() - t_start
    page.wait_for_timeout(1500)
    stall = page.evaluate("window.__stall")
    view = next(f for f in page.frames if "/viewer/" in f.url)
    lat, pipe = [], []
    for _ in range(trials):
        page.wait_for_timeout(900)
        page.keyboard.down("ArrowRight")
        page.wait_for_timeout(400)
        page.keyboard.up("ArrowRight")
    page.wait_for_timeout(800)
    keys = page.evaluate("window.__keys")
    tip = view.evaluate("window.__tip")
    draws = np.array(view.evaluate("window.__draws"))
    ctx.close()
    tip_t = np.array([t for t, _ in tip])
    tip_y = np.array([y for _, y in tip])
    for k in keys:
        # the first tip update after the key press that moves the tip outward (−y)
        idx = np.flatnonzero(tip_t > k)
        moved = None
        for i in idx[:40]:
            if i > 0 and tip_y[i] < tip_y[i - 1] - 1e-4:
                moved = tip_t[i]
                break
        if moved is None:
            continue
        pipe.append(moved - k)
        after = draws[draws >= moved]
        if len(after):
            lat.append(after[0] - k)
    span = (draws[-1] - draws[0]) / 1000 if len(draws) > 1 else float("nan")
    fps = (len(draws) - 1) / span if span else float("nan")
    return {"lat": np.array(lat), "pipe": np.array(pipe), "fps": fps, "trials": trials,
            "shown": shown, "stall": stall}


def report(name: str, r: dict) -> None:
    lat, pipe = r["lat"], r["pipe"]
    print(f"-- {name}")
    if len(lat):
        print(f"key press → tip moves in the rendered view: {len(lat)} of {r['trials']} "
              f"trials, p50 {np.percentile(lat, 50):.0f} ms, p95 {np.percentile(lat, 95):.0f} "
              f"ms, max {lat.max():.0f} ms   target p95 < 80 ms")
    else:
        print("key press → tip: no trial measured")
    if len(pipe):
        print(f"key press → the tip update arrives in the view (before rendering): "
              f"p50 {np.percentile(pipe, 50):.0f} ms, p95 {np.percentile(pipe, 95):.0f} ms")
    print(f"Start → the page shows the run: {r['shown']:.2f} s (countdown 1 s); longest "
          f"main-thread stall from Start to 1.5 s after: {r['stall'] / 1000:.2f} s")
    print(f"view frame rate (frames in which WebGL drew): {r['fps']:.1f} fps"
          + ("   target ≥ 20 fps" if "480" in name else ""))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    import tempfile
    from playwright.sync_api import sync_playwright
    tmp = Path(tempfile.mkdtemp())
    srv = Server(tmp, study_text="familiarisation_s = 600.0\nrun_s = 10.0\n")
    out = {}
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            for name, vp, q in (("1280 × 900, the browser's resolution", (1280, 900), ""),
                                ("480 × 320, ?dpr=0.5", (480, 320), "?dpr=0.5")):
                out[name] = measure(b, srv, args.trials, vp, q)
            b.close()
    finally:
        srv.stop()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; Chromium headless, "
          "software WebGL (SwiftShader), loopback")
    for name, r in out.items():
        report(name, r)


if __name__ == "__main__":
    main()
