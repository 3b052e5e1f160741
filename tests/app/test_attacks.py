"""Issue 22 §8 and §9 against a real `lisc serve`, with bystanders driving beside each
attack (tests/app/attacks.py): idle connections past the open-file limit, and huge request
headers. Each failed on the code before issue 22 (§8: every login and add-subject failed
for 25 s; §9: a 50 MB header was parsed on the event loop for 4.2 s)."""
import json
import resource
import socket
import threading
import time
import urllib.request

import pytest

from .attacks import Bystanders, header_flood, missed_between, ticks
from .conftest import TOKEN, Server, http

pytestmark = [pytest.mark.e2e, pytest.mark.alone]   # a real server process
# alone: it counts a bystander's missed ticks, so it runs after the parallel e2e pass, on
# cores no other test uses

STUDY = 'name = "attacks"\nfamiliarisation_s = 60.0\nrun_s = 60.0\n'


def _rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def test_idle_connections_past_the_file_limit_leave_the_dashboard_reachable(tmp_path):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 2000:        # this test's own 1,100 sockets
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
    srv = Server(tmp_path, viewer=False, study_text=STUDY, nofile=(1024, 1024))
    idle = []
    try:
        log = (tmp_path / "server.log").read_text()
        assert "lisc: open-file limit 1024;" in log
        by = Bystanders(srv, 1, prefix="BI")
        t0 = ticks(srv)
        for _ in range(1100):
            try:
                idle.append(socket.create_connection(("127.0.0.1", srv.port), timeout=5))
            except OSError:
                pass
        time.sleep(0.5)
        ok = 0
        for i in range(13):
            code, _ = http(srv.url + "/login", method="POST",
                           data=json.dumps({"token": TOKEN}).encode(), timeout=5)
            ok += code == 200
            code, _ = http(srv.url + "/api/x/studies/1/subjects", method="POST",
                           data=json.dumps({"code": f"FD{i}"}).encode(), token=TOKEN,
                           timeout=5)
            ok += code == 200
        t1 = ticks(srv)
        missed = by.stop()
        assert ok == 26, ok
        # the idle ones were closed to make room, the server kept ticking
        assert missed_between(t0, t1) <= 4 and missed[0] <= 4, (missed_between(t0, t1), missed)
    finally:
        for s in idle:
            s.close()
        srv.stop()


def test_the_soft_file_limit_is_raised_and_logged(tmp_path):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard <= 1024:
        pytest.fail(f"this machine's hard open-file limit is {hard}: nothing to raise")
    srv = Server(tmp_path, viewer=False, study_text=STUDY, nofile=(1024, hard))
    try:
        log = (tmp_path / "server.log").read_text()
        assert f"lisc: open-file limit {hard} (raised from 1024)" in log, log
    finally:
        srv.stop()


def test_huge_headers_get_431_at_once_and_cost_nothing(tmp_path):
    srv = Server(tmp_path, viewer=False, study_text=STUDY)
    try:
        by = Bystanders(srv, 1, prefix="BH")
        rss0 = _rss_mb(srv.proc.pid)
        # one header just over the limit: the reply is a 431 with the security headers
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        s.sendall(b"GET /login HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 70000 + b"\r\n\r\n")
        reply = s.recv(4096)
        s.close()
        assert reply.startswith(b"HTTP/1.1 431 "), reply[:80]
        assert b"x-content-type-options: nosniff" in reply
        # a long request line too
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        s.sendall(b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 431 ")
        s.close()
        # headers under the limit still work
        req = urllib.request.Request(srv.url + "/login", headers={"X-Ok": "a" * 30000})
        assert urllib.request.urlopen(req, timeout=5).status == 200
        t0 = ticks(srv)
        started = time.monotonic()
        results = header_flood(srv.port, 50 * 1024 * 1024, n=8)
        took = time.monotonic() - started
        t1 = ticks(srv)
        rss1 = _rss_mb(srv.proc.pid)
        missed = by.stop()
    finally:
        srv.stop()
    sent = [r[1] for r in results]
    # the server stops reading at 64 KiB: what a client gets in is the sockets' buffers
    assert max(sent) < 16 * 1024 * 1024, sent
    assert took < 10, took
    assert rss1 - rss0 < 50, (rss0, rss1)
    assert missed_between(t0, t1) <= 2 and missed[0] <= 2, (missed_between(t0, t1), missed)
    print(f"8 × 50 MB headers: {took:.2f} s, sent {[round(x / 2**20, 1) for x in sent]} MiB, "
          f"RSS {rss0:.0f} → {rss1:.0f} MB, missed {missed_between(t0, t1)}, {results}")


def test_sigterm_during_a_viewer_flood_is_bounded(tmp_path):
    """Issue 22 §10: SIGTERM during a relay flood took up to 2.2 s (bound 1.5 s)."""
    import asyncio
    import signal
    from .attacks import camera_message, relay_flood, viewer_key
    from .conftest import new_subject
    srv = Server(tmp_path, viewer=True, study_text=STUDY)
    try:
        _, tok = new_subject(srv.url, "T1")
        att = viewer_key(srv, tok)
        flood = threading.Thread(target=lambda: asyncio.run(
            relay_flood(srv, att["key"], 6.0, camera_message())), daemon=True)
        flood.start()
        time.sleep(2.0)
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        srv.proc.wait(10)
        took = time.monotonic() - t0
        att["close"]()
    finally:
        srv.stop()
    assert srv.proc.returncode == 0
    assert took < 1.5, took
    print(f"SIGTERM during a viewer flood: exit in {took:.2f} s")
