"""The live runs of the server, one owner per piece of state:

========================  ==============================================================
:mod:`.run`               a run (:class:`LiveRun`): loop, held input, pauses, view; and
                          :class:`RunContext`, all it may reach outside itself
:mod:`.ticks`             :class:`TickGroups`: the shared 25 Hz tasks that tick the runs
:mod:`.channel`           :class:`SubjectChannel`: the subject's one open socket
:mod:`.manager`           :class:`SessionManager`: which runs and sockets exist, the end
                          of each run, the shutdown
========================  ==============================================================

Everything here runs on the event loop. Other threads reach it only by scheduling work on
the loop: viser's (through :class:`app.scene.ViewerHub`) and the sample writer's (through
:meth:`SessionManager.call_soon`).
"""
from .channel import SubjectChannel
from .manager import NoActiveRun, SessionManager
from .run import VIEW_CODES, LiveRun, RunContext
from .ticks import TickGroups

__all__ = ["SessionManager", "NoActiveRun", "LiveRun", "RunContext", "SubjectChannel", "TickGroups",
           "VIEW_CODES"]
