"""Attacks against a real `lisc serve` with bystanders beside them (used by test_security.py
and bench/attacks.py; issue 22 §1, §8, §9).

A bystander is a subject driving their practice run through a scripted page (input 30 times
a second). What an attack costs them is read, as the issue asks, from the server's tick
counters (``/api/x/ticks`` before and after the attack's window) and from the runs table
(``missed_ticks`` of their run, recorded when it is aborted after the window).
"""
from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import websockets

from study import storage as st

from .conftest import Server, SubjectSocket, api, new_subject, wait_written


def run_async(coro):
    """``asyncio.run(coro)`` in a thread of its own: after Playwright's sync API has run in a
    module, the main thread has an event loop running and ``asyncio.run`` refuses."""
    box: dict = {}

    def target():
        try:
            box["value"] = asyncio.run(coro)
        except BaseException as exc:   # re-raised in the caller's thread
            box["error"] = exc
    t = threading.Thread(target=target)
    t.start()
    t.join()
    if "error" in box:
        raise box["error"]
    return box.get("value")


class Bystanders:
    """``n`` subjects driving their practice runs in a thread of their own, until
    :meth:`stop` aborts the runs and returns each run's ``missed_ticks``."""

    def __init__(self, srv: Server, n: int = 2, prefix: str = "B"):
        self.srv = srv
        self.subjects = [new_subject(srv.url, f"{prefix}{time.monotonic_ns() % 10**9}{i}")
                         for i in range(n)]
        self.frames = 0          # viser messages the bystanders' views received
        self._running = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._drive()), daemon=True)
        self._thread.start()
        if not self._running.wait(30):
            raise RuntimeError("the bystanders' runs did not start")

    async def _drive(self):
        async def view(key):   # the bystander's 3D view: a viser client reading its frames
            try:
                async with viser_connect(self.srv, key) as vw:
                    await vw.send(camera_message())
                    while not self._stop.is_set():
                        try:
                            await asyncio.wait_for(vw.recv(), 0.5)
                            self.frames += 1
                        except asyncio.TimeoutError:
                            pass
            except (websockets.ConnectionClosed, websockets.InvalidStatus, OSError):
                return

        async def one(tok, started):
            url = f"ws://127.0.0.1:{self.srv.port}/ws/s/{tok}"
            views = []
            async with SubjectSocket(url, axes=(0.2, -0.1)) as ws:
                await ws.send('{"type": "start"}')
                while not self._stop.is_set():
                    try:
                        m = json.loads(await asyncio.wait_for(ws.recv(), 0.5))
                    except asyncio.TimeoutError:
                        continue
                    except websockets.ConnectionClosed:
                        break
                    if m.get("type") == "viewer" and not views:
                        views.append(asyncio.create_task(view(m["key"])))
                    if m.get("type") == "state" and m.get("phase") == "running":
                        started.set()
            for v in views:
                v.cancel()
        flags = [asyncio.Event() for _ in self.subjects]
        tasks = [asyncio.create_task(one(tok, f)) for (_, tok), f in zip(self.subjects, flags)]
        await asyncio.wait_for(asyncio.gather(*(f.wait() for f in flags)), 30)
        self._running.set()
        await asyncio.gather(*tasks, return_exceptions=True)

    def stop(self) -> list:
        """Abort the runs; ``missed_ticks`` of each, from the runs table."""
        for sid, _ in self.subjects:
            api(self.srv.url, f"/api/x/subjects/{sid}/abort", {"reason": "bystander done"})
        self._stop.set()
        self._thread.join(10)
        wait_written(self.srv.url)
        store = st.open_store(str(self.srv.db))
        try:
            out = []
            for sid, _ in self.subjects:
                runs = st.list_runs(store=store, subject_id=sid)
                out.append(sum(r.missed_ticks or 0 for r in runs))
            return out
        finally:
            store.close()


def ticks(srv: Server) -> dict:
    return api(srv.url, "/api/x/ticks")


def missed_between(before: dict, after: dict) -> int:
    return int(after["missed"] - before["missed"])


def viewer_key(srv: Server, tok: str) -> str:
    """Start the subject's practice run on a socket of its own and return its viewer key;
    the socket stays open (its pump keeps the run from pausing) until the returned
    handle's ``close()``."""
    got: dict = {}
    ready = threading.Event()
    done = threading.Event()

    async def go():
        url = f"ws://127.0.0.1:{srv.port}/ws/s/{tok}"
        async with SubjectSocket(url) as ws:   # the run waits for its view: it never runs
            await ws.send('{"type": "start"}')
            while "key" not in got:
                m = json.loads(await asyncio.wait_for(ws.recv(), 15))
                if m["type"] == "viewer":
                    got["key"] = m["key"]
            ready.set()
            while not done.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    pass
                except websockets.exceptions.ConnectionClosed:
                    return   # the server stopped (a SIGTERM test): 1012, as it should
    t = threading.Thread(target=lambda: asyncio.run(go()), daemon=True)
    t.start()
    if not ready.wait(20):
        raise RuntimeError("no viewer key")
    got["close"] = lambda: (done.set(), t.join(5))
    return got


def viser_connect(srv: Server, key: str):
    import viser
    return websockets.connect(f"ws://127.0.0.1:{srv.port}/v/{key}",
                              subprotocols=[f"viser-v{viser.__version__}"],
                              origin=f"http://127.0.0.1:{srv.port}", max_size=None,
                              open_timeout=5)


def camera_message() -> bytes:
    import msgspec
    return msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [0.0, 0.0, 60.0], "fov": 0.35, "near": 0.01, "far": 1000.0,
        "image_height": 720, "image_width": 1280, "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, 0.0, 1.0]})


async def relay_flood(srv: Server, key: str, seconds: float, payload: bytes) -> dict:
    """Send ``payload`` as fast as the relay takes it for ``seconds``, reconnecting whenever
    it is closed. Counts: messages sent, closes with 1008, refused reconnections, and
    handshakes cut off (the server going down while one was under way)."""
    out = {"sent": 0, "closed_1008": 0, "refused": 0, "cut": 0, "connections": 0}
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            async with viser_connect(srv, key) as ws:
                out["connections"] += 1
                while time.monotonic() < t_end:
                    await ws.send(payload)
                    out["sent"] += 1
                    if out["sent"] % 200 == 0:
                        await asyncio.sleep(0)
        except websockets.InvalidStatus:
            out["refused"] += 1
            await asyncio.sleep(0.2)
        except websockets.InvalidMessage:
            out["cut"] += 1
            await asyncio.sleep(0.2)
        except websockets.ConnectionClosed as exc:
            if exc.rcvd is not None and exc.rcvd.code == 1008:
                out["closed_1008"] += 1
            await asyncio.sleep(0.05)
        except OSError:
            await asyncio.sleep(0.2)
    return out


def header_flood(port: int, size: int, n: int = 8) -> list:
    """``n`` connections at once, each sending a request whose one header is ``size``
    bytes; what each got back first (the status line, or how it ended)."""
    results = [None] * n

    def one(i):
        s = socket.create_connection(("127.0.0.1", port), timeout=30)
        try:
            s.sendall(b"GET /login HTTP/1.1\r\nHost: x\r\nX-Big: ")
            chunk = b"a" * 65536
            sent = 0
            try:
                while sent < size:
                    s.sendall(chunk)
                    sent += len(chunk)
                s.sendall(b"\r\n\r\n")
            except OSError:
                pass
            try:
                data = s.recv(200)
                results[i] = data.split(b"\r\n", 1)[0].decode(errors="replace") or "closed"
            except OSError as exc:
                results[i] = f"error {exc.__class__.__name__}"
            results[i] = (results[i], sent)
        finally:
            s.close()
    ts = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    return results
