"""A live view's per-tick poses, sent to the browser past viser's per-client machinery.

Each tick a live view moves four scene nodes: six small viser messages. Through viser, each
client's messages go into its buffer, a task on viser's own thread windows them, encodes the
window (msgpack, then zstd) and writes it over a loopback websocket to the app's relay
(:mod:`app.routes.viewer`), which reads it again on the event loop and writes it to the
browser. At 50 live views that path cost 43 % of a core on viser's thread beside the loop's
share (docs/benchmarks.md). Here the poses are encoded on the loop, in viser's own wire
format, and the view's relay writes them to the browser itself: one encoding and one write
per view and tick.

What still goes through viser: the scene's nodes (created once) and the view's switches
(the camera and the scene's root). The arm's length and the tip's trail, sent with the
poses, are viser's own messages serialized by viser (``as_serializable_dict``). The browser must never get a pose before the node it
moves, so a view's poses go direct only once its relay has forwarded the frame that carried
the latest pose sent through viser (the scene's first pose is one): until then they go
through viser, and the relay decodes the frames it forwards, looking for that pose
(:meth:`DirectView.saw`). A view whose relay never sees it keeps viser's path.

viser 1.1.1's wire format (pinned; ``viser/infra/_infra.py``, ``_message_producer``): an
8-byte little-endian length of the msgpack payload, an 8-byte length of its zstd
compression, the compressed payload, then the binary buffers, each 8-byte aligned. The
payload is ``{"messages": [...], "timestampSec": ..., "binaryBufferLengths": [...]}``, each
message the dict ``Message.as_serializable_dict(buffers)`` gives.
"""
from __future__ import annotations

import asyncio
import time

__all__ = ["FrameEncoder", "DirectView", "position_message", "orientation_message",
           "WORLD"]

#: The scene node whose pose marks a view's frames (:class:`app.scene.SceneView`'s world).
WORLD = "/root/world"


def position_message(name: str, position: tuple, owner: str) -> dict:
    """viser's ``SetPositionMessage`` as its ``as_serializable_dict()`` gives it."""
    return {"name": name, "position": position, "owner": owner, "type": "SetPositionMessage"}


def orientation_message(name: str, wxyz: tuple, owner: str) -> dict:
    """viser's ``SetOrientationMessage`` as its ``as_serializable_dict()`` gives it."""
    return {"name": name, "wxyz": wxyz, "owner": owner, "type": "SetOrientationMessage"}


class FrameEncoder:
    """Encodes and decodes viser frames (one per server; used on the event loop only: a
    zstd context is not shared between threads)."""

    def __init__(self):
        import msgspec
        import zstandard
        self._encode = msgspec.msgpack.Encoder().encode
        self._decode = msgspec.msgpack.Decoder().decode
        self._zstd = zstandard.ZstdCompressor(level=1)   # viser's own level
        self._unzstd = zstandard.ZstdDecompressor()
        self.frames = 0     # frames encoded

    def encode(self, messages) -> bytes:
        """One frame of ``messages``: dicts as :func:`position_message` gives them, or
        viser ``Message`` objects (serialized by viser itself, numpy arrays as binary
        buffers after the payload, each 8-byte aligned, as viser does)."""
        buffers: list = []
        dicts = [m if isinstance(m, dict) else m.as_serializable_dict(buffers)
                 for m in messages]
        inner = self._encode({"messages": dicts, "timestampSec": time.perf_counter(),
                              "binaryBufferLengths": [b.nbytes for b in buffers]})
        packed = self._zstd.compress(inner)
        self.frames += 1
        parts = [len(inner).to_bytes(8, "little"), len(packed).to_bytes(8, "little"), packed]
        offset = 16 + len(packed)
        for b in buffers:
            pad = -offset % 8
            parts += [bytes(pad), b]
            offset += pad + b.nbytes
        return b"".join(parts)

    def messages(self, frame: bytes) -> list:
        """The messages of one viser frame (its binary buffers left out). ValueError if it
        is not one."""
        if len(frame) < 16:
            raise ValueError("a viser frame has a 16-byte header")
        n_inner = int.from_bytes(frame[:8], "little")
        n_packed = int.from_bytes(frame[8:16], "little")
        if 16 + n_packed > len(frame) or n_inner > 1 << 26:
            raise ValueError("a viser frame's sizes do not fit it")
        try:
            inner = self._unzstd.decompress(frame[16:16 + n_packed], max_output_size=n_inner)
            body = self._decode(inner)
        except Exception as exc:   # zstd's and msgspec's own errors
            raise ValueError(f"not a viser frame: {exc}") from None
        msgs = body.get("messages") if isinstance(body, dict) else None
        if not isinstance(msgs, list):
            raise ValueError("a viser frame's payload has no messages")
        return msgs


class DirectView:
    """One relay connection's direct path: the view puts its newest poses, the relay sends
    them (the newest only: a pose that was not sent yet is stale once the next one comes).

    Lives on the event loop (the view's tick and the relay both run there)."""

    def __init__(self, encoder: FrameEncoder):
        self._encoder = encoder
        self._pending: dict | None = None     # (type, node) or viser's key -> message
        self._wake = asyncio.Event()
        self.open = True
        self.synced = False        # the direct path is in use
        self._seen = None          # the world's position in the last frame forwarded
        self.sent = 0              # frames sent by this path (for the tests and benches)

    # -- the view's side ----------------------------------------------------------------
    def ready(self, through_viser) -> bool:
        """True once the relay has forwarded the frame with ``through_viser``, the world's
        position last sent through viser (so everything sent through viser before it, the
        scene's nodes included, is in the browser's hands)."""
        if not self.synced and self.open and through_viser is not None \
                and self._seen == through_viser:
            self.synced = True
        return self.synced and self.open

    def put(self, messages) -> None:
        """The view's newest messages (:func:`position_message`,
        :func:`orientation_message` or viser ``Message`` objects), to be sent in one frame
        with those not sent yet; of two for the same node and field the newer replaces
        the older (each is the field's whole value)."""
        pending = self._pending
        if pending is None:
            pending = self._pending = {}
        for m in messages:
            key = (m["type"], m["name"]) if isinstance(m, dict) else m.redundancy_key()
            pending.pop(key, None)     # the newer goes last, after what it may depend on
            pending[key] = m
        self._wake.set()

    # -- the relay's side ---------------------------------------------------------------
    def saw(self, frame: bytes) -> None:
        """A frame from viser was forwarded to the browser: note the world's position in
        it (until the direct path is in use; frames that are not viser's are ignored)."""
        if self.synced:
            return
        try:
            msgs = self._encoder.messages(frame)
        except ValueError:
            return
        for m in msgs:
            if isinstance(m, dict) and m.get("type") == "SetPositionMessage" \
                    and m.get("name") == WORLD:
                p = m.get("position")
                if isinstance(p, (list, tuple)) and len(p) == 3:
                    self._seen = tuple(p)

    async def next_frame(self) -> bytes:
        """The next frame to send (waits for the view's next poses)."""
        while self._pending is None:
            self._wake.clear()
            await self._wake.wait()
        msgs, self._pending = self._pending, None
        self.sent += 1
        return self._encoder.encode(list(msgs.values()))

    def close(self) -> None:
        self.open = False
        self._pending = None
