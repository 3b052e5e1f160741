"""One load-generating process: many headless subjects, each a websocket client driven by a
virtual subject at 25 Hz (see bench/load.py, which starts these).

Per session: open the subject socket, start the practice run and then the first condition
run (lisc) or just connect (bare), and from its own 25 Hz timer send the virtual subject's
axes with a sequence number: closing the loop on the state it is sent, or (``replay`` in the
spec, bench/load.py's default) replaying the axes of an offline drive of a virtual subject,
which costs the clients 40 % less and the server the same (see bench/load.py). Each state
message echoes the last input applied (``ack``); input-to-state latency is the time from
sending input ``seq`` to receiving the first state with ``ack == seq``. With ``viewer``,
the session also opens viser's websocket with its key (as the subject page's embedded view
does) and reads every frame.

The clients share the server's cores, so what they cost is taken from the server: they use
picows (the websocket frames in C, callbacks instead of a task per read) and orjson, and
each session's 25 Hz input is a timer callback on the loop, not a task that sleeps.
Only latencies inside the measuring window [t_start, t_end] (wall clock) are kept.

Run: python bench/load_client.py SPEC.json OUT.json   (pip install -e '.[bench]')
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
import orjson

from controllers import PAPER_PARAMS, published_controller_set
from study.simulation.virtual_subject import SubjectTraits, VirtualSubject

DT = 0.04


def viewer_hello() -> bytes:
    """The first message viser's client sends: its camera. viser counts a client as
    connected (and calls the server's connect callbacks) only after it."""
    import msgspec
    return msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 60.0],
        "fov": 0.35, "near": 0.01, "far": 1000.0, "image_height": 720, "image_width": 1280,
        "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0]})


def _listener(on_frame, on_closed, errors: list):
    """A picows listener calling ``on_frame(frame)`` for each data frame; what it raises is
    kept in ``errors`` (the bench prints them) and ends the connection."""
    from picows import WSListener, WSMsgType

    class Listener(WSListener):
        def on_ws_frame(self, transport, frame):
            if frame.msg_type in (WSMsgType.TEXT, WSMsgType.BINARY):
                try:
                    on_frame(frame)
                except Exception as exc:
                    errors.append(repr(exc))
                    transport.disconnect()
            elif frame.msg_type == WSMsgType.CLOSE:
                transport.send_close(frame.get_close_code())
                transport.disconnect()

        def on_ws_disconnected(self, transport):
            on_closed()
    return Listener


class Session:
    def __init__(self, spec: dict, i: int, target: str, cs, replay: list | None = None):
        self.spec, self.i, self.target = spec, i, target
        # The subject is blinded: it models the loop as the plain vehicle controller.
        self.vs = None if replay is not None else \
            VirtualSubject(SubjectTraits(seed=1000 + i), "NC", cs, PAPER_PARAMS)
        # one recorded drive's axes, each session from its own place in it
        self.replay = replay
        self.replay_k = (97 * i) % len(replay) if replay else 0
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
        self.ws = None
        self.viewers: list = []
        self.done: asyncio.Future | None = None

    def in_window(self, now: float) -> bool:
        return self.spec["t_start"] <= now <= self.spec["t_end"]

    async def run(self) -> None:
        import picows
        self._text_type = picows.WSMsgType.TEXT
        spec = self.spec
        loop = asyncio.get_running_loop()
        self.done = loop.create_future()
        try:
            self.ws, _ = await picows.ws_connect(
                _listener(self._frame, self._closed, self.errors), self.target,
                websocket_handshake_timeout=60, max_frame_size=2 ** 22)
            if spec["mode"] == "lisc":
                self._send_text(b'{"type": "start"}')
            # subjects are not in phase
            t0 = loop.time() + random.random() * DT
            loop.call_at(t0, self._tick, t0, 1)
            try:
                await asyncio.wait_for(asyncio.shield(self.done),
                                       spec["t_end"] + 5 - time.time())
            except asyncio.TimeoutError:
                pass
        except Exception as exc:  # report, don't hide: the bench prints these
            self.errors.append(repr(exc))
        finally:
            self._finish()
            for w in [self.ws, *self.viewers]:
                if w is not None and not w.is_disconnected:
                    w.disconnect()

    def _finish(self) -> None:
        if self.done is not None and not self.done.done():
            self.done.set_result(None)

    def _closed(self) -> None:
        self._finish()

    def _send_text(self, data: bytes) -> None:
        if self.ws is not None and not self.ws.is_disconnected:
            self.ws.send(self._text_type, data)

    def _tick(self, t0: float, k: int) -> None:
        """The 25 Hz input, drift-free: the k-th send is due at t0 + (k - 1) dt."""
        if self.done.done():
            return
        active = self.running or self.spec["mode"] != "lisc"
        if not active:
            ax = (0.0, 0.0)
        elif self.replay is not None:
            ax = self.replay[self.replay_k]
            self.replay_k = (self.replay_k + 1) % len(self.replay)
        else:
            ax = self.vs.act(np.asarray(self.x, dtype=float), 0.0)
            ax = (round(ax[0], 4), round(ax[1], 4))
        self.seq += 1
        self.sent[self.seq] = time.time()
        self._send_text(orjson.dumps({"type": "input", "axes": ax, "seq": self.seq}))
        asyncio.get_running_loop().call_at(t0 + k * DT, self._tick, t0, k + 1)

    def _frame(self, frame) -> None:
        if not frame.fin:
            self.errors.append("a fragmented message (the bench reads single frames)")
            self._finish()
            return
        now = time.time()
        m = orjson.loads(frame.get_payload_as_memoryview())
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
                self._finish()                      # the measured run is over
                return
            self._send_text(b'{"type": "start"}')   # practice done: start the first run
        elif kind == "viewer" and m.get("key"):
            asyncio.get_running_loop().create_task(self._viewer(m["key"]))
        elif kind in ("error", "refused"):
            self.errors.append(m.get("message"))
        if now > self.spec["t_end"]:
            self._finish()

    async def _viewer(self, key: str) -> None:
        import picows
        import viser
        from picows import WSMsgType

        from app.view_frames import WORLD, FrameEncoder
        frames = FrameEncoder()
        # Through the app's own port (its relay to viser), with the page's Origin.
        base = self.target.split("/ws/")[0]
        origin = "http://" + base.split("://", 1)[1]

        def on_frame(frame) -> None:
            self.viewer_frames += 1
            self.viewer_bytes += frame.payload_size
            now = time.time()
            if not frame.fin:
                self.errors.append("viewer: a fragmented message")
            elif self.in_window(now) and frame.msg_type == WSMsgType.BINARY and any(
                    m.get("name") == WORLD and m.get("type") == "SetPositionMessage"
                    for m in frames.messages(frame.get_payload_as_bytes())):
                self.viewer_poses += 1
        try:
            vw, _ = await picows.ws_connect(
                _listener(on_frame, lambda: None, self.errors), f"{base}/v/{key}",
                websocket_handshake_timeout=60, max_frame_size=2 ** 26,
                extra_headers={"Origin": origin,
                               "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}"})
            self.viewers.append(vw)
            vw.send(WSMsgType.BINARY, viewer_hello())
        except Exception as exc:
            self.errors.append("viewer: " + repr(exc))


def replay_axes(path: str) -> list:
    """The drives bench/load.py recorded ((subjects, ticks, 2) in a .npy file), as lists of
    axes tuples rounded as the closed-loop client sends them."""
    table = np.load(path)
    if table.ndim != 3 or table.shape[2] != 2 or not table.shape[0] or not table.shape[1]:
        raise ValueError(f"replay: expected (subjects, ticks, 2) axes, got {table.shape}")
    return [[tuple(a) for a in drive.round(4).tolist()] for drive in table]


async def amain(spec: dict) -> list:
    drives = replay_axes(spec["replay"]) if spec.get("replay") else None
    cs = None if drives else published_controller_set()
    sessions = [Session(spec, i, t, cs, drives[i % len(drives)] if drives else None)
                for i, t in zip(spec["ids"], spec["targets"])]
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
        import picows  # noqa: F401
        import uvloop
    except ImportError as exc:
        sys.exit(f"bench/load_client.py needs the bench extra: pip install -e '.[bench]' ({exc})")
    Path(sys.argv[2]).write_text(json.dumps(uvloop.run(amain(spec))))


if __name__ == "__main__":
    main()
