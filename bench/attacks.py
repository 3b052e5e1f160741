"""What an attack costs the subjects beside it (issue 22 §1, §8, §9). Prints figures; not a
timed test.

Run: .venv/bin/python bench/attacks.py [--window 10] [--bystanders 2]

A real `lisc serve` with the 3D view; ``--bystanders`` subjects drive their practice runs
with their views connected (tests/app/attacks.py). For each attack, in one run: a control
window with no attack, then the attack for the same time. The bystanders' cost is read from
the server's tick counters (``/api/x/ticks``) around each window and from the runs table
(``missed_ticks``) at the end, as the issue asks.

* viewer flood: one relay connection sends camera messages as fast as it can (then a type
  the relay drops), reconnecting whenever it is closed;
* idle connections: 1,100 connections that send nothing, against a server started with a
  soft and hard open-file limit of 1,024; meanwhile 13 logins and 13 add-subjects;
* huge headers: 8 connections at once, each sending a 50 MB header.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import resource
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.app.attacks import (Bystanders, camera_message, header_flood, missed_between,
                               relay_flood, ticks, viewer_key)
from tests.app.conftest import TOKEN, Server, http, new_subject

STUDY = 'name = "bench attacks"\nfamiliarisation_s = 120.0\nrun_s = 60.0\n'


def _rss(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def viewer_flood(tmp: Path, window: float, n: int) -> None:
    import msgspec
    srv = Server(tmp / "flood", viewer=True, study_text=STUDY)
    try:
        _, tok = new_subject(srv.url, "ATT")
        att = viewer_key(srv, tok)
        by = Bystanders(srv, n, prefix="BF")
        time.sleep(2.0)
        tc = ticks(srv)
        time.sleep(window)
        t0 = ticks(srv)
        cam = asyncio.run(relay_flood(srv, att["key"], window, camera_message()))
        t1 = ticks(srv)
        other = asyncio.run(relay_flood(srv, att["key"], window,
                                        msgspec.msgpack.encode({"type": "GuiUpdateMessage"})))
        t2 = ticks(srv)
        frames = by.frames
        missed = by.stop()
        att["close"]()
    finally:
        srv.stop()
    print(f"viewer flood, {n} bystanders with views, {window:g} s windows:")
    print(f"  control: server missed {missed_between(tc, t0)} ticks")
    print(f"  camera flood: sent {cam['sent']}, closed 1008 ×{cam['closed_1008']}, refused "
          f"×{cam['refused']}; server missed {missed_between(t0, t1)}")
    print(f"  dropped-type flood: sent {other['sent']}, closed 1008 ×{other['closed_1008']}, "
          f"refused ×{other['refused']}; server missed {missed_between(t1, t2)}")
    print(f"  bystanders' runs (control + both floods), missed ticks: {missed}; their views "
          f"received {frames} viser messages")


def idle_connections(tmp: Path, window: float) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 2000:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
    srv = Server(tmp / "fd", viewer=False, study_text=STUDY, nofile=(1024, 1024))
    idle = []
    try:
        by = Bystanders(srv, 1, prefix="BI")
        t0 = ticks(srv)
        start = time.monotonic()
        for _ in range(1100):
            try:
                idle.append(socket.create_connection(("127.0.0.1", srv.port), timeout=5))
            except OSError:
                pass
        ok, times = 0, []
        for i in range(13):
            s = time.monotonic()
            code, _ = http(srv.url + "/login", method="POST",
                           data=json.dumps({"token": TOKEN}).encode(), timeout=5)
            ok += code == 200
            code, _ = http(srv.url + "/api/x/studies/1/subjects", method="POST",
                           data=json.dumps({"code": f"FD{i}"}).encode(), token=TOKEN,
                           timeout=5)
            ok += code == 200
            times.append(time.monotonic() - s)
        time.sleep(max(0.0, start + window - time.monotonic()))   # the rest of the window
        t1 = ticks(srv)
        missed = by.stop()
    finally:
        for s in idle:
            s.close()
        srv.stop()
    print(f"idle connections: {len(idle)} opened against soft = hard = 1024 open files; "
          f"{ok}/26 logins and add-subjects answered 200 (each pair in ≤ "
          f"{max(times):.2f} s); server missed {missed_between(t0, t1)} ticks; bystander's "
          f"run missed {missed[0]}")


def huge_headers(tmp: Path) -> None:
    srv = Server(tmp / "hdr", viewer=False, study_text=STUDY)
    try:
        by = Bystanders(srv, 1, prefix="BH")
        rss0 = _rss(srv.proc.pid)
        t0 = ticks(srv)
        s = time.monotonic()
        res = header_flood(srv.port, 50 * 1024 * 1024, n=8)
        took = time.monotonic() - s
        t1 = ticks(srv)
        rss1 = _rss(srv.proc.pid)
        missed = by.stop()
    finally:
        srv.stop()
    codes = sorted({r[0] for r in res})
    print(f"8 × 50 MB headers at once: answered {codes} in {took:.2f} s; the clients got "
          f"{max(r[1] for r in res) / 2**20:.1f} MiB in at most (socket buffers); server RSS "
          f"{rss0:.0f} → {rss1:.0f} MB; server missed {missed_between(t0, t1)} ticks; "
          f"bystander's run missed {missed[0]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=10.0)
    ap.add_argument("--bystanders", type=int, default=2)
    a = ap.parse_args()
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"lisc-attacks-{os.getpid()}"
    for d in ("flood", "fd", "hdr"):
        (tmp / d).mkdir(parents=True, exist_ok=True)
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
          f"; clients on the same cores as the server")
    viewer_flood(tmp, a.window, a.bystanders)
    idle_connections(tmp, a.window)
    huge_headers(tmp)


if __name__ == "__main__":
    main()
