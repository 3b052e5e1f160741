"""What one running server holds (``app.state.lisc``), reached by routes only through the
dependencies in :mod:`app.deps`."""
from __future__ import annotations

import dataclasses
import threading
from typing import TYPE_CHECKING

from study import storage as st
from study.protocol.service import LoadedStudy, load_study
from study.storage.writer import SampleWriter

from .auth import AuthLimiter, ExperimenterSessions
from .config import Settings
from .live import SessionManager
from .probe import Probes
from .replay import Replays

if TYPE_CHECKING:   # the viewer imports the app's heavier parts (viser)
    from .scene import ViewerHub

__all__ = ["AppState"]


@dataclasses.dataclass
class AppState:
    """The server's parts: the settings, the store and its sample writer, the live runs,
    the viewer hub (None with --no-viewer), the replays and the screening's view probes, the experimenter token and its
    failed-attempt backoff, and a cache of the loaded studies."""
    settings: Settings
    store: st.Store
    writer: SampleWriter
    sessions: SessionManager
    viewer: ViewerHub | None
    replays: Replays | None
    token: str
    limiter: AuthLimiter
    probes: Probes | None = None
    freezer: object | None = None     # app.gc_policy.SurvivorFreezer, with freeze_survivors
    logins: ExperimenterSessions = dataclasses.field(default_factory=ExperimenterSessions)
    _studies: dict = dataclasses.field(default_factory=dict)
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def study(self, study_id: int) -> LoadedStudy:
        """The study (loaded once; routes in worker threads share the cache)."""
        with self._lock:
            s = self._studies.get(study_id)
        if s is None:
            s = load_study(store=self.store, study_id=study_id)
            with self._lock:
                s = self._studies.setdefault(study_id, s)
        return s
