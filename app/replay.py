"""Replays of recorded runs in the experimenter's viser view, moved by a time slider.

A registry: each open replay has a viewer key; the hub calls its connect and disconnect
callbacks on the event loop, :meth:`Replays.seek` runs there too (an async route), and
:meth:`Replays.close` gives the key back. At most :data:`MAX_OPEN` replays stay open: the
oldest closes when another opens (a dashboard left open elsewhere cannot pile them up).
"""
from __future__ import annotations

import dataclasses
import threading

import numpy as np

from controllers.plant import poses
from study import storage as st
from study.protocol.steps import course

from .scene import SceneView

__all__ = ["Replays", "MAX_OPEN"]

#: Replays open at once (per server).
MAX_OPEN = 4


@dataclasses.dataclass
class _Replay:
    samples: np.ndarray
    track: object
    client: object = None
    scene: SceneView | None = None

    def connected(self, client) -> None:
        self.client, self.scene = client, None
        if len(self.samples):   # the replay shows where the run starts as soon as it opens
            self.show(0)

    def gone(self) -> None:
        self.client = self.scene = None

    def show(self, k: int) -> None:
        if self.scene is None:
            self.scene = SceneView(self.client, self.track)
        x = self.samples
        k = min(k, len(x) - 1)
        # the trail as the run drew it (the tip every 5th sample), not the path of the seeks
        trail = [poses(self.track, j, x[j, 3:7]).tip_xy for j in range(max(0, k - 595), k, 5)]
        self.scene.update(k, x[k, 3:7], trail=trail)


class Replays:
    """The open replays of one server: ``study_for(study_id)`` gives a loaded study."""

    def __init__(self, store: st.Store, hub, study_for):
        self._store, self._hub, self._study_for = store, hub, study_for
        self._lock = threading.Lock()      # open() runs in a worker thread (it reads the db)
        self._open: dict[str, _Replay] = {}

    def open(self, run: st.RunRow) -> str:
        """A new replay of ``run``: its viewer key (for the dashboard's iframe)."""
        samples = st.get_samples(store=self._store, run_id=run.id)
        subject = st.get_subject(store=self._store, subject_id=run.subject_id)
        study = self._study_for(subject.study_id)
        r = _Replay(samples, course(run.kind, run.trajectory, study.config, study.params.v))
        key = self._hub.new_key(r.connected, r.gone, subject_id=run.subject_id, run_id=run.id)
        with self._lock:
            self._open[key] = r
            oldest = list(self._open)[:-MAX_OPEN]
        for k in oldest:
            self.close(k)
        return key

    def seek(self, key: str, k: int) -> bool:
        """Show sample ``k``; False when no such replay is open or its view has not
        connected yet."""
        with self._lock:
            r = self._open.get(key)
        if r is None or r.client is None or len(r.samples) == 0:
            return False
        r.show(k)
        return True

    def close(self, key: str) -> bool:
        with self._lock:
            r = self._open.pop(key, None)
        if r is None:
            return False
        self._hub.drop_key(key)
        return True

    def close_all(self) -> None:
        with self._lock:
            keys = list(self._open)
        for k in keys:
            self.close(k)

    def __len__(self) -> int:
        return len(self._open)
