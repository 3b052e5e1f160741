"""One load-generating process: many headless subjects, each a websocket client driven by a
virtual subject at 25 Hz (see bench/load.py, which starts these).

Per session: open the subject socket, start the practice run and then the first condition
run (lisc) or just connect (bare), and from its own 25 Hz timer send the virtual subject's
axes with a sequence number. Each state message echoes the last input applied (``ack``);
input-to-state latency is the time from sending input ``seq`` to receiving the first state
with ``ack == seq``. With ``viewer``, the session also opens viser's websocket with its key
(as the subject page's embedded view does) and reads every frame.

Only latencies inside the measuring window [t_start, t_end] (wall clock) are kept.

Run: python bench/load_client.py SPEC.json OUT.json
"""
from __future__ import annotations

import asyncio
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import websockets

from controllers import PAPER_PARAMS, published_controller_set
from study.simulation.virtual_subject import SubjectTraits, VirtualSubject


def viewer_hello() -> bytes:
    """The first message viser's client sends: its camera. viser counts a client as
    connected (and calls the server's connect callbacks) only after it."""
    import msgspec
    return msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 60.0],
        "fov": 0.35, "near": 0.01, "far": 1000.0, "image_height": 720, "image_width": 1280,
        "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0]})


class Session:
    def __init__(self, spec: dict, i: int, target: str, cs):
        self.spec, self.i, self.target = spec, i, target
        # The subject is blinded: it models the loop as the plain vehicle controller.
        self.vs = VirtualSubject(SubjectTraits(seed=1000 + i), "NC", cs, PAPER_PARAMS)
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.running = False       # a condition run (not practice) is ticking
        self.sent: dict = {}
        self.lat: list = []
        self.states = 0
        self.viewer_bytes = 0
        self.viewer_frames = 0
        self.viewer_poses = 0      # frames in the window that moved the scene's world
        self.errors: list = []
        self.seq = 0
        self.reached_run = False

    def in_window(self, now: float) -> bool:
        return self.spec["t_start"] <= now <= self.spec["t_end"]

    async def run(self) -> None:
        spec = self.spec
        try:
            async with websockets.connect(self.target, max_size=2 ** 22, compression=None,
                                          open_timeout=60, ping_interval=None) as ws:
                if spec["mode"] == "lisc":
                    await ws.send('{"type": "start"}')
                tasks = [asyncio.create_task(self._send(ws))]
                try:
                    await asyncio.wait_for(self._recv(ws, tasks), spec["t_end"] + 5 - time.time())
                except asyncio.TimeoutError:
                    pass
                for t in tasks:
                    t.cancel()
        except Exception as exc:  # report, don't hide: the bench prints these
            self.errors.append(repr(exc))

    async def _viewer(self, key: str) -> None:
        import viser

        from app.view_frames import WORLD, FrameEncoder
        frames = FrameEncoder()
        # Through the app's own port (its relay to viser), with the page's Origin.
        base = self.target.split("/ws/")[0]
        url = f"{base}/v/{key}"
        origin = "http://" + base.split("://", 1)[1]
        try:
            async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"],
                                          max_size=None, compression=None, open_timeout=60,
                                          ping_interval=None, origin=origin) as vw:
                await vw.send(viewer_hello())
                async for frame in vw:
                    self.viewer_frames += 1
                    self.viewer_bytes += len(frame)
                    now = time.time()
                    if self.in_window(now) and isinstance(frame, bytes) and any(
                            m.get("name") == WORLD and m.get("type") == "SetPositionMessage"
                            for m in frames.messages(frame)):
                        self.viewer_poses += 1
                    if now > self.spec["t_end"] + 2:
                        return
        except Exception as exc:
            self.errors.append("viewer: " + repr(exc))

    async def _recv(self, ws, tasks) -> None:
        loads = json.loads
        async for raw in ws:
            now = time.time()
            m = loads(raw)
            kind = m.get("type")
            if kind == "state":
                self.states += 1
                self.x = m.get("x") or self.x
                self.running = m.get("phase") == "running" and not m.get("practice", False)
                if self.running:
                    self.reached_run = True
                ack = m.get("ack")
                if ack is not None:
                    t = self.sent.pop(ack, None)
                    if t is not None and self.in_window(t):
                        self.lat.append(now - t)
                    if len(self.sent) > 100:  # superseded inputs are never acked
                        for s in [s for s in self.sent if s < ack]:
                            del self.sent[s]
            elif kind == "step_changed":
                if self.reached_run:
                    return                      # the measured run is over
                await ws.send('{"type": "start"}')  # practice done: start the first run
            elif kind == "viewer" and m.get("key"):
                tasks.append(asyncio.create_task(self._viewer(m["key"])))
            elif kind in ("error", "refused"):
                self.errors.append(m.get("message"))
            if now > self.spec["t_end"]:
                return

    async def _send(self, ws) -> None:
        dt = 0.04
        await asyncio.sleep(random.random() * dt)   # subjects are not in phase
        t0 = time.perf_counter()
        k = 0
        while True:
            k += 1
            active = self.running or self.spec["mode"] != "lisc"
            ax = self.vs.act(np.asarray(self.x, dtype=float), 0.0) if active else (0.0, 0.0)
            self.seq += 1
            self.sent[self.seq] = time.time()
            await ws.send(json.dumps({"type": "input", "axes": [round(ax[0], 4),
                                                                round(ax[1], 4)],
                                      "seq": self.seq}))
            delay = t0 + k * dt - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)


async def amain(spec: dict) -> list:
    cs = published_controller_set()
    sessions = [Session(spec, i, t, cs) for i, t in zip(spec["ids"], spec["targets"])]
    # Connect gradually, as subjects arrive, rather than all in the same millisecond.
    tasks = []
    for s in sessions:
        tasks.append(asyncio.create_task(s.run()))
        await asyncio.sleep(spec.get("stagger_s", 0.01))
    await asyncio.gather(*tasks)
    return [{"lat": s.lat, "states": s.states, "reached_run": s.reached_run,
             "viewer_frames": s.viewer_frames, "viewer_bytes": s.viewer_bytes,
             "viewer_poses": s.viewer_poses,
             "errors": s.errors[:5]} for s in sessions]


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    try:
        import uvloop
        res = uvloop.run(amain(spec))
    except ImportError:
        res = asyncio.run(amain(spec))
    Path(sys.argv[2]).write_text(json.dumps(res))


if __name__ == "__main__":
    main()
