"""The live runs of the server, one owner per piece of state:

========================  ==============================================================
:mod:`.run`               a run (:class:`LiveRun`): its closed loop and its parts; and
                          :class:`RunContext`, all it may reach outside itself
:mod:`.pauses`            :class:`Pauses`: why a run does not tick, and for how long
:mod:`.input_gate`        :class:`InputGate`: the held input, sequence numbers, silence
:mod:`.run_view`          :class:`RunView`: the subject's viewer and view mode
:mod:`.ports`             the typed ports a run is written against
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
from .input_gate import InputGate
from .pauses import Pauses
from .run import LiveRun, RunContext
from .run_view import VIEW_CODES, RunView
from .ticks import TickGroups

__all__ = ["SessionManager", "NoActiveRun", "LiveRun", "RunContext", "SubjectChannel", "TickGroups",
           "VIEW_CODES", "Pauses", "InputGate", "RunView"]
