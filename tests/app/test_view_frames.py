"""A live view's poses past viser's per-client machinery (app.view_frames, issue 23 §1): the
frames are viser's own format, and a real viser scene switches to them only after its relay
has forwarded the pose it last sent through viser."""
import asyncio
import time

import msgspec
import numpy as np
import pytest
import zstandard

from app.view_frames import (WORLD, DirectView, FrameEncoder, orientation_message,
                             position_message)
from tests.polling import wait_for


def _viser_frame(messages) -> bytes:
    """A frame as viser 1.1.1's ``_message_producer`` builds it (no binary buffers)."""
    inner = msgspec.msgpack.encode({"messages": messages, "timestampSec": 1.0,
                                    "binaryBufferLengths": ()})
    packed = zstandard.ZstdCompressor(level=1).compress(inner)
    return len(inner).to_bytes(8, "little") + len(packed).to_bytes(8, "little") + packed


def test_the_messages_are_viser_s_own_dicts_and_frames_decode_as_viser_s():
    from viser import _messages as vm
    p = vm.SetPositionMessage("/root/tip", (1.5, -2.25, 0.75))
    p.owner = "7"
    q = vm.SetOrientationMessage("/root/boom", (0.5, 0.0, 0.0, 0.5))
    q.owner = "7"
    mine = [position_message("/root/tip", (1.5, -2.25, 0.75), "7"),
            orientation_message("/root/boom", (0.5, 0.0, 0.0, 0.5), "7")]
    assert mine == [p.as_serializable_dict([]), q.as_serializable_dict([])]
    enc = FrameEncoder()
    frame = enc.encode(mine)
    n_inner, n_packed = (int.from_bytes(frame[i:i + 8], "little") for i in (0, 8))
    assert len(frame) == 16 + n_packed      # no binary buffers, no padding
    body = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(
        frame[16:], max_output_size=n_inner))
    assert body["binaryBufferLengths"] == [] and body["timestampSec"] > 0
    # what viser's client decodes: viser's own dicts (msgpack arrays for tuples)
    listed = [{k: list(v) if isinstance(v, tuple) else v for k, v in m.items()}
              for m in (p.as_serializable_dict([]), q.as_serializable_dict([]))]
    assert body["messages"] == listed
    assert enc.messages(_viser_frame(mine)) == listed


def test_the_direct_path_waits_for_the_pose_last_sent_through_viser():
    d = DirectView(FrameEncoder())
    sent = (-3.0, 1.25, 0.0)
    assert not d.ready(sent) and not d.ready(None)
    d.saw(b"not a frame")                        # ignored, as is a frame without the world
    d.saw(_viser_frame([position_message("/root/tip", sent, "1")]))
    assert not d.ready(sent)
    d.saw(_viser_frame([position_message(WORLD, (-2.0, 1.25, 0.0), "1")]))   # an older one
    assert not d.ready(sent)
    d.saw(_viser_frame([orientation_message(WORLD, (1.0, 0.0, 0.0, 0.0), "1"),
                        position_message(WORLD, sent, "1")]))
    assert d.ready(sent) and d.ready((9.0, 9.0, 9.0))   # in use from then on
    # the relay sends the newest poses only
    d.put([position_message("/root/tip", (0.0, 0.0, 0.0), "1"),
           position_message("/root/head", (5.0, 0.0, 0.0), "1")])
    d.put([position_message("/root/tip", (1.0, 2.0, 3.0), "1")])
    frame = asyncio.run(d.next_frame())
    # the newest pose of each node, none lost of a node the newer put did not move
    assert d._encoder.messages(frame) == [
        {**position_message("/root/head", (5.0, 0.0, 0.0), "1"), "position": [5.0, 0.0, 0.0]},
        {**position_message("/root/tip", (1.0, 2.0, 3.0), "1"), "position": [1.0, 2.0, 3.0]}]
    assert d.sent == 1
    d.close()
    assert not d.ready(sent)


@pytest.fixture
def viser_client():
    """A real viser server and one client connected to it (its first frames read)."""
    import viser
    import websockets.sync.client as wsc

    from bench.load_client import viewer_hello
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    clients = []
    server.on_client_connect(clients.append)
    ws = wsc.connect(f"ws://127.0.0.1:{server.get_port()}/",
                     subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
    ws.send(viewer_hello())
    wait_for(lambda: clients, timeout=10)
    try:
        yield clients[0], ws
    finally:
        ws.close()
        server.stop()


def _frames(ws, seconds: float) -> list:
    """The frames the client gets within ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            out.append(ws.recv(timeout=max(0.01, end - time.monotonic())))
        except TimeoutError:
            break
    return out


def test_a_scene_sends_its_poses_direct_only_after_its_relay_forwarded_the_last_one(
        viser_client):
    from app.scene import SceneView
    from controllers.references import TrackConfig, make_track
    client, ws = viser_client
    track = make_track(TrackConfig(kind="step", duration=10.0, v=5.0))
    d = DirectView(FrameEncoder())
    scene = SceneView(client, track, direct=d)       # the scene and its first pose: viser
    assert d.sent == 0 and d._pending is None
    scene.update(1, (0.0, 0.0, 0.0, 0.0))            # not forwarded yet: through viser again
    assert d._pending is None
    frames = _frames(ws, 1.0)
    for f in frames:                                 # the relay forwards them
        d.saw(f)
    enc = FrameEncoder()
    worlds = [m for f in frames for m in enc.messages(f)
              if m.get("name") == WORLD and m["type"] == "SetPositionMessage"]
    assert worlds, "viser sent no pose of the world"
    length = scene._length
    scene.update(2, (0.0, 0.0, 0.8, 0.0))            # now direct: nothing more through viser
    assert d.synced and d._pending is not None and scene._length != length
    pending = list(d._pending.values())
    poses = pending[:6]
    assert [(m["type"], m["name"]) for m in poses] == [
        ("SetPositionMessage", WORLD), ("SetOrientationMessage", WORLD),
        ("SetPositionMessage", "/root/boom"), ("SetOrientationMessage", "/root/boom"),
        ("SetPositionMessage", "/root/head"), ("SetPositionMessage", "/root/tip")]
    assert all(m["owner"] == client.scene._owner_id for m in poses)
    # the arm's new length: viser's own props message, the handle reading it back
    assert [(type(m).__name__, m.name, m.updates) for m in pending[6:]] == [
        ("SceneNodeUpdateMessage", "/root/boom", {"scale": (scene._length, 1.0, 1.0)})]
    assert scene.arm.scale == (scene._length, 1.0, 1.0)
    # the handles read the new pose (viser's public API stays right)
    tip = next(m for m in poses if m["name"] == "/root/tip")
    assert tuple(scene.tip.position) == pytest.approx(tip["position"])
    sent = enc.messages(asyncio.run(d.next_frame()))
    assert [m["type"] for m in sent] == [m["type"] for m in poses] + ["SceneNodeUpdateMessage"]
    # k = 5: the trail too, its segments as a binary buffer after the payload, as viser has it
    for k in (3, 4, 5):
        scene.update(k, (0.0, 0.0, 0.8, 0.0))
    frame = asyncio.run(d.next_frame())
    n_inner, n_packed = (int.from_bytes(frame[i:i + 8], "little") for i in (0, 8))
    body = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(
        frame[16:16 + n_packed], max_output_size=n_inner))
    trail = next(m for m in body["messages"] if m["name"] == "/root/world/trail")
    assert trail["updates"]["points"] == {"__binary_index": 0, "dtype": "<f4"}
    seg = scene._segments()
    assert seg.shape == (1, 2, 3) and body["binaryBufferLengths"] == [seg.nbytes]
    start = 16 + n_packed + (-(16 + n_packed) % 8)
    assert frame[start:] == seg.tobytes() and start % 8 == 0
    np.testing.assert_array_equal(scene.trail.points, seg)
    # viser itself sent nothing of the scene after the switch
    after = [m for f in _frames(ws, 0.5) for m in enc.messages(f)]
    assert [m for m in after if "name" in m] == [], after
