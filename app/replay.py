"""Replays of recorded runs in the experimenter's viser view, moved by a time slider."""
from __future__ import annotations

import threading

from controllers.plant import poses
from study import store as st
from study.protocol import course

from .scene import SceneView

__all__ = ["Replays"]


class Replays:
    def __init__(self):
        self._lock = threading.Lock()
        self._open: dict = {}   # key -> dict(samples, track, client, scene)

    def open(self, state, run: dict) -> str:
        samples = st.get_samples(store=state.store, run_id=run.id)
        subject = st.get_subject(store=state.store, subject_id=run.subject_id)
        study = state.study(subject.study_id)
        track = course(run.kind, run.trajectory, study.config, study.params.v)
        entry = {"samples": samples, "track": track, "client": None, "scene": None}

        def connected(client):
            entry["client"] = client
            if len(samples):   # the replay shows where the run starts as soon as it opens
                entry["scene"] = SceneView(client, track)
                entry["scene"].update(0, samples[0, 3:7])

        key = state.viewer.new_key(connected, lambda: entry.update(client=None, scene=None))
        with self._lock:
            self._open[key] = entry
        return key

    def seek(self, key: str, k: int) -> bool:
        with self._lock:
            e = self._open.get(key)
        if e is None or e["client"] is None or len(e["samples"]) == 0:
            return False
        if e["scene"] is None:
            e["scene"] = SceneView(e["client"], e["track"])
        k = min(k, len(e["samples"]) - 1)
        x = e["samples"]
        # the trail as the run drew it (the tip every 5th sample), not the path of the seeks
        trail = [poses(e["track"], j, x[j, 3:7]).tip_xy for j in range(max(0, k - 595), k, 5)]
        e["scene"].update(k, x[k, 3:7], trail=trail)
        return True
