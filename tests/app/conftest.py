"""A real `lisc serve` in a subprocess, on free ports, with a short study."""
import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from tests.chromium import CHROMIUM, CHROMIUM_ARGS, launch  # noqa: F401 (re-exported)

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "test-experimenter-token-0123456789"

SHORT_STUDY = """
name = "browser test"
seed = 3
familiarisation_s = 4.0
run_s = 4.0
"""


def http(url, *, method="GET", data: bytes | None = None, token: str | None = None,
         timeout: float = 10, source: str | None = None):
    """``(status, body)`` of one request; HTTP errors are returned, not raised. ``source``:
    send it from that loopback address (the token backoff is per address)."""
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    if source is not None:
        import http.client as hc
        from urllib.parse import urlsplit
        u = urlsplit(url)
        c = hc.HTTPConnection(u.hostname, u.port, timeout=timeout,
                                       source_address=(source, 0))
        try:
            c.request(method, u.path + (f"?{u.query}" if u.query else ""), body=data,
                      headers=headers)
            r = c.getresponse()
            return r.status, r.read()
        finally:
            c.close()
    req = urllib.request.Request(url, method=method, data=data, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def api(url, path, body=None, token=TOKEN):
    """JSON in and out; raises on an HTTP error (for steps that must work)."""
    req = urllib.request.Request(url + path, method="POST" if body is not None else "GET",
                                 data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {token}",
                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def wait_written(url, timeout: float = 15.0) -> dict:
    """Until what the server had queued for the database when called is committed: nothing
    pending, or (a run still ticking always has rows pending) two commits since the call,
    the second of which took its rows after the call. Returns the writer's status."""
    deadline = time.monotonic() + timeout
    w = api(url, "/api/x/health")["writer"]
    seen = [w["committed_rows"]]
    while not (w["pending_rows"] == 0 and w["pending_events"] == 0) and len(seen) < 3:
        assert time.monotonic() < deadline, f"the writer did not commit within {timeout} s: {w}"
        time.sleep(0.05)
        w = api(url, "/api/x/health")["writer"]
        if w["committed_rows"] > seen[-1]:
            seen.append(w["committed_rows"])
    return w


def new_subject(url, code):
    """A subject added by the experimenter who has consented and read the instructions."""
    s = api(url, "/api/x/studies/1/subjects", {"code": code})
    tok = s["link"].split("/")[-1]
    for step in ("consent", "instructions"):
        api(url, f"/api/s/{tok}/{step}", {}, token="")
    return s["id"], tok


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


#: The test servers' scheduling priority. The scripted subjects, the fuzzers and Chromium
#: run on the same 2 cores as the server they test; in a study they sit on other machines.
#: A raised priority (as root, as in CI) keeps the tests' own load from descheduling the
#: server's 25 Hz loop, which the 0-missed-tick assertions would otherwise count against it.
SERVER_NICE = -5


def server_priority():
    if os.geteuid() == 0:
        os.nice(SERVER_NICE)


class Server:
    def __init__(self, tmp: Path, *, viewer=True, study_text=SHORT_STUDY, extra_args=(),
                 db: Path | None = None, nofile: tuple | None = None):
        self.tmp = tmp
        self.port = free_port()
        self.viewer_port = free_port()
        self.db = db or tmp / "lisc.db"
        study = tmp / "study.toml"
        study.write_text(study_text)
        args = [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port), "--db",
                str(self.db), "--study", str(study), "--viewer-port", str(self.viewer_port),
                "--countdown", "1"]
        if not viewer:
            args.append("--no-viewer")
        args += list(extra_args)
        env = {**os.environ, "LISC_TOKEN": TOKEN}
        self.log = open(tmp / "server.log", "a")
        def start():
            server_priority()
            if nofile is not None:   # (soft, hard) limit on open files, as some systems set
                import resource
                resource.setrlimit(resource.RLIMIT_NOFILE, nofile)
        self.proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT, preexec_fn=start)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.time() + 30
        while time.time() < deadline:
            try:
                urllib.request.urlopen(self.url + "/login", timeout=1)
                return
            except OSError:
                if self.proc.poll() is not None:
                    raise RuntimeError((tmp / "server.log").read_text())
                time.sleep(0.2)
        raise RuntimeError("server did not start")

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


@pytest.fixture
def walks(monkeypatch):
    """The calls of gc.get_freeze_count (each walks the whole frozen heap, the GIL held):
    what the collector's policy and the ticks route must not do while runs are live."""
    import gc
    calls = []
    count = gc.get_freeze_count

    def counted():
        calls.append(1)
        return count()
    monkeypatch.setattr(gc, "get_freeze_count", counted)
    return calls


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("srv"))
    yield s
    s.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()


class SubjectSocket:
    """A scripted subject page: the socket, plus what the page's worker does (the held axes
    sent 30 times a second with an increasing ``seq``), so runs never pause for silent input.
    ``async with SubjectSocket(url) as ws``: ``ws.send``/``ws.recv`` as on the socket;
    set ``ws.axes`` to move the stick, ``ws.silent = True`` to freeze the page."""

    def __init__(self, url: str, axes=(0.0, 0.0), hz: float = 30.0):
        self.url, self.axes, self.hz = url, list(axes), hz
        self.silent = False
        self.seq = 0
        self.ws = None
        self._task = None

    async def __aenter__(self):
        import asyncio
        import websockets
        self.ws = await websockets.connect(self.url)
        self._task = asyncio.create_task(self._pump())
        return self

    async def _pump(self):
        import asyncio
        while True:
            if not self.silent:
                self.seq += 1
                try:
                    await self.ws.send(json.dumps({"type": "input", "axes": self.axes,
                                                   "seq": self.seq}))
                except Exception:
                    return
            await asyncio.sleep(1.0 / self.hz)

    async def send(self, text):
        await self.ws.send(text)

    async def recv(self):
        return await self.ws.recv()

    async def close(self):
        self._task.cancel()
        await self.ws.close()

    def abort(self):
        """The network is cut: no close frame."""
        self._task.cancel()
        self.ws.transport.abort()

    async def __aexit__(self, *exc):
        self._task.cancel()
        try:
            await self.ws.close()
        except Exception:
            pass
