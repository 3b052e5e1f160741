"""The viser view: one viser server beside FastAPI, one per-client scene per session.

viser is not ASGI; it runs its own websocket server (its own thread and port), bound to
127.0.0.1 whatever ``--host`` is: the only port reachable from the network is the app's.
The subject page embeds viser's client (served by FastAPI from the installed viser
package, so client and server versions match) with ``?websocket=ws://<app>/v/<viewer
key>``; the app's own route (:mod:`app.routes.viewer`) checks the key and the Origin,
allows one connection per key and relays to viser only the client messages a view needs.
The key pairs a viser client with a session. Only that client's scene (``client.scene``)
is ever written, so subjects see only their own run.

Scene nodes are named after what they show, never after the condition.
"""
from __future__ import annotations

import math
import secrets
import threading

import numpy as np

from controllers.plant import poses

__all__ = ["ViewerHub", "SceneView"]


def _wxyz_z(yaw: float):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _move(handle, position, wxyz=None) -> None:
    """Queue a node's new pose as viser's own messages, skipping the public setters' per-call
    casting and comparisons (a third of the tick's cost with 50 views; viser 1.1.1 pinned).
    The handle's cached pose is kept in step so the public API still reads it right."""
    from viser import _messages
    impl = handle._impl
    impl.position[:] = position
    impl.api._queue_scene_message(_messages.SetPositionMessage(impl.name, position))
    if wxyz is not None:
        impl.wxyz[:] = wxyz
        impl.api._queue_scene_message(_messages.SetOrientationMessage(impl.name, wxyz))


class SceneView:
    """The scene of one session in one viser client: road, references, tractor, arm, tip.

    The camera rides with the tractor in both views, so the scene is built in the tractor's
    frame: the tractor and the camera stand still and the world (road, both references, the
    tip's trail) moves under them, one frame transform per tick. Moving the camera instead
    cost 0.7 ms a tick in viser's camera setters (look-at, up vector), more than the rest
    of the scene; see docs/benchmarks.md.
    """

    def __init__(self, client, track, *, top_down: bool = True):
        self.client = client
        self.track = track
        self._top_down = None
        self._length = -1.0
        self._trail: list = []
        sc = client.scene
        with client.atomic():
            sc.set_up_direction("+z")
            step = 5
            X, Y = track.X[::step], track.Y[::step]
            pts = np.stack([X, Y, np.full_like(X, 0.01)], axis=1)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)
            self.world = sc.add_frame("/world", show_axes=False)
            sc.add_line_segments("/world/road", seg, (205, 205, 200), thickness=7.0)
            sc.add_line_segments("/world/ref/vehicle", seg + [0, 0, 0.02], (120, 120, 120),
                                 thickness=0.12)
            rx, ry = track.red_line()
            rp = np.stack([rx[::step], ry[::step], np.full(len(rx[::step]), 0.04)], axis=1)
            sc.add_line_segments("/world/ref/tip", np.stack([rp[:-1], rp[1:]], axis=1),
                                 (220, 30, 30), thickness=0.12)
            self.trail = sc.add_line_segments("/world/trail", np.zeros((1, 2, 3)),
                                              (20, 60, 220), thickness=0.06)
            sc.add_box("/vehicle", (40, 110, 60), (4.0, 2.2, 1.0), position=(0.0, 0.0, 0.5))
            self.arm = sc.add_box("/arm", (230, 160, 20), (1.0, 0.15, 0.15),
                                  position=(0.0, -1.0, 0.9))
            self.tip = sc.add_icosphere("/tip", radius=0.25, color=(20, 60, 220),
                                        position=(0.0, -2.56, 0.9))
            client.camera.fov = math.radians(20.0)
        self.top_down = top_down
        self.update(0, (0.0, 0.0, 0.0, 0.0))

    @property
    def top_down(self) -> bool:
        return self._top_down

    @top_down.setter
    def top_down(self, value: bool) -> None:
        value = bool(value)
        if value == self._top_down:
            return
        self._top_down = value
        c = self.client.camera
        pose = ((4.0, -1.3, 60.0), (4.0, -1.3, 0.0), (1.0, 0.0, 0.0)) if value else \
            ((-9.0, 0.0, 6.0), (6.0, -1.5, 0.0), (0.0, 0.0, 1.0))
        with self.client.atomic():  # in the tractor's frame: once per view, not per tick
            c.position, c.look_at, c.up_direction = pose

    def update(self, k: int, x) -> None:
        """Move everything to sample k with state x (one atomic update, then flush)."""
        tr = self.track
        k = min(k, len(tr.t) - 1)
        p = poses(tr, k, x)
        vx, vy = p.vehicle_xy
        h = p.vehicle_heading
        ch, sh = math.cos(h), math.sin(h)

        def local(px, py):  # world → tractor frame: R(−h)·(p − v)
            dx, dy = px - vx, py - vy
            return ch * dx + sh * dy, -sh * dx + ch * dy

        bx, by = local(*p.arm_base_xy)
        tx, ty = local(*p.tip_xy)
        c = self.client
        if k % 5 == 0:
            self._trail.append(p.tip_xy)
            self._trail = self._trail[-120:]
        length = max(0.1, math.hypot(tx - bx, ty - by))
        with c.atomic():
            _move(self.world, (-(ch * vx + sh * vy), sh * vx - ch * vy, 0.0), _wxyz_z(-h))
            _move(self.arm, ((bx + tx) / 2, (by + ty) / 2, 0.9),
                  _wxyz_z(math.atan2(ty - by, tx - bx)))
            _move(self.tip, (tx, ty, 0.9))
            if abs(length - self._length) > 0.01:  # a props message: only when it shows
                self._length = length
                self.arm.scale = (length, 1.0, 1.0)
            if k % 5 == 0 and len(self._trail) > 1:
                t = np.array(self._trail)
                pts = np.concatenate([t, np.full((len(t), 1), 0.05)], axis=1)
                self.trail.points = np.stack([pts[:-1], pts[1:]], axis=1)
        c.flush()


class ViewerHub:
    """The viser server and the pairing of viser clients with sessions."""

    def __init__(self, port: int):
        import viser
        # Loopback only: clients reach it through the app's authenticated relay.
        self.server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
        self.port = self.server.get_port()
        if self.port != port and port != 0:
            self.server.stop()
            raise OSError(f"the viewer's internal port {port} is in use "
                          "(choose another with --viewer-port)")
        self._lock = threading.Lock()
        self._relayed: set = set()   # keys with an open relay connection
        self._pending: dict = {}     # key -> callback(client) when its client connects
        self._clients: dict = {}     # key -> ClientHandle
        self._gone: dict = {}        # key -> callback() when its client disconnects
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    def stop(self) -> None:
        self.server.stop()

    def new_key(self, on_connect, on_disconnect) -> str:
        key = secrets.token_urlsafe(18)
        with self._lock:
            self._pending[key] = on_connect
            self._gone[key] = on_disconnect
        return key

    def drop_key(self, key: str) -> None:
        with self._lock:
            self._pending.pop(key, None)
            self._gone.pop(key, None)
            self._clients.pop(key, None)

    def claim(self, key: str) -> str | None:
        """Reserve ``key`` for one relay connection: None when reserved, else the reason."""
        with self._lock:
            if key not in self._pending:
                return "unknown viewer key"
            if key in self._relayed:
                return "this view is already open elsewhere"
            self._relayed.add(key)
        return None

    def release(self, key: str) -> None:
        with self._lock:
            self._relayed.discard(key)

    def _key_of(self, client) -> str | None:
        # viser 1.1.1: the websocket path the client connected with (pinned version).
        conn = self.server._websock_server._live_connections.get(client.client_id)
        path = getattr(getattr(conn, "request", None), "path", "") or ""
        path = path.split("?")[0]
        return path[len("/v/"):] if path.startswith("/v/") else None

    def _on_connect(self, client) -> None:
        client.gui.configure_theme(show_logo=False, show_share_button=False)
        client.gui.main_panel.minimize()  # the subject needs the view, not viser's panel
        key = self._key_of(client)
        with self._lock:
            cb = self._pending.get(key) if key else None
            if cb is not None:
                self._clients[key] = client
        if cb is not None:
            cb(client)

    def _on_disconnect(self, client) -> None:
        with self._lock:
            key = next((k for k, c in self._clients.items() if c is client), None)
            if key is not None:
                self._clients.pop(key, None)
            cb = self._gone.get(key) if key else None
        if cb is not None:
            cb()
