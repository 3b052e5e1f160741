"""The screening page's frame-rate probe of the real view (issue 24 §2).

A probe is the study's own 3D scene (:class:`app.scene.SceneView`: ground, road, reference,
tractor, arm, trail) in a viser client, moved along the familiarisation course at the run's
25 Hz for :data:`PROBE_S` from the moment its client connects, as a run moves it. The page
counts the animation frames of the view's window, as the subject page does during a run
(its "the view is slow" notice), so the figure the study judges is the figure of the view
the person would drive in, not of a cheaper drawing.

Anyone with the enrolment link may ask for a probe, and each costs a viser client and its
scene, so at most :data:`MAX_OPEN` are open at once (a further one is refused, and the page
asks again), a probe's key ends :data:`PROBE_S` after its connection or
:data:`UNCLAIMED_S` after it was issued, and one connection is allowed per key (the hub's
rule). Nothing here names a condition: a probe is before enrolment and has none.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging

import numpy as np

from controllers.references import TICK_S   # the scene moves as often as a run's does
from study.protocol.steps import StepKind, course

from .scene import SceneView

__all__ = ["Probes", "ProbesFull", "MAX_OPEN", "PROBE_S", "UNCLAIMED_S"]

#: Probes open at once (per server).
MAX_OPEN = 8
#: How long a probe's scene moves once its client has connected (s): the page waits 2.5 s
#: (the scene arrives and its first frames compile shaders: counted from 1 s, the probe
#: read 20 fps where the run drew 29), then counts 3 s of frames.
PROBE_S = 8.0
#: A key whose client has not connected by then ends (s).
UNCLAIMED_S = 20.0
log = logging.getLogger("lisc.probe")


class ProbesFull(Exception):
    """:data:`MAX_OPEN` probes are open: ask again in a few seconds."""


@dataclasses.dataclass
class _Probe:
    track: object
    task: asyncio.Task | None = None


class Probes:
    """The open probes of one server. Every method runs on the event loop (the hub calls
    the connect and disconnect callbacks there), so the registry needs no lock."""

    def __init__(self, hub):
        self._hub = hub
        self._open: dict[str, _Probe] = {}

    def open(self, study) -> str:
        """A new probe of ``study``'s view (a :class:`study.protocol.service.LoadedStudy`):
        its viewer key, for ``/v/<key>``. :class:`ProbesFull` if :data:`MAX_OPEN` are open."""
        if len(self._open) >= MAX_OPEN:
            raise ProbesFull(f"{MAX_OPEN} device checks are running on this server")
        p = _Probe(course(StepKind.FAMILIARISATION, "step", study.config, study.params.v))
        key = self._hub.new_key(lambda client: self._connected(key, client),
                                lambda: self.close(key))
        self._open[key] = p
        p.task = asyncio.get_running_loop().create_task(self._expire(key, UNCLAIMED_S))
        return key

    def _connected(self, key: str, client) -> None:
        p = self._open.get(key)
        if p is None:
            return
        if p.task is not None:
            p.task.cancel()
        p.task = asyncio.get_running_loop().create_task(self._animate(key, p, client))

    async def _animate(self, key: str, p: _Probe, client) -> None:
        """Build the scene and move it every tick for :data:`PROBE_S`, then end the key
        (which closes the view). viser's messages are queued here, on the loop, as a live
        run's are."""
        try:
            scene = SceneView(client, p.track)
            x = np.zeros(4)
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            k = 0
            n = len(p.track.t)
            while loop.time() - t0 < PROBE_S:
                scene.update(k % n, x)
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * TICK_S - loop.time()))
        except Exception:   # the client left mid-build: the key ends all the same
            log.warning("a device check's view ended early", exc_info=True)
        finally:
            self._open.pop(key, None)
            self._hub.drop_key(key)

    async def _expire(self, key: str, after: float) -> None:
        await asyncio.sleep(after)
        self.close(key)

    def close(self, key: str) -> None:
        p = self._open.pop(key, None)
        if p is None:
            return
        if p.task is not None and p.task is not asyncio.current_task():
            p.task.cancel()
        self._hub.drop_key(key)

    def close_all(self) -> None:
        for k in list(self._open):
            self.close(k)

    def __len__(self) -> int:
        return len(self._open)
