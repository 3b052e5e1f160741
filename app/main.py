"""The FastAPI app: ``create_app(settings)``; the lifespan opens the store, recovers runs cut
off by a crash, starts the sample writer and the viser server, and stops them on exit."""
from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from study import storage as st
from study.protocol.config import StudyConfig, load_config
from study.protocol.steps import ProtocolError
from study.protocol.service import create_study
from study.storage.writer import SampleWriter

from .auth import ExperimenterSessions, SameOrigin
from .config import Settings, experimenter_token
from .auth import AuthLimiter
from .limits import BodyLimit
from .pages import STATIC
from .probe import Probes
from .replay import Replays
from .security import SecurityHeaders
from .routes import experimenter, join, status, subject, viewer
from .live import NoActiveRun, SessionManager
from .state import AppState

log = logging.getLogger("lisc.app")

__all__ = ["create_app"]



#: how often online subjects are checked for abandonment (issue 24 §3)
SWEEP_S = 60.0


def abandon_now(state: AppState) -> list[int]:
    """Abandon the online subjects of every open study who have been idle too long; a
    subject whose socket is open or whose run is live here, or on another worker, is not
    idle. The ids abandoned (in a worker thread)."""
    from study.protocol.service import abandon_inactive
    sessions = state.sessions
    active = set(sessions.connected) | set(sessions.snapshots)
    if sessions.cluster is not None:
        active |= set(sessions.cluster.remote)
    out = []
    for row in st.list_studies(store=state.store):
        study = state.study(row.id)
        if study.config.enrolment.open:
            out += abandon_inactive(store=state.store, study=study, active=active)
    return out


async def _sweep_abandoned(state: AppState) -> None:
    while True:
        await asyncio.sleep(SWEEP_S)
        try:
            gone = await asyncio.to_thread(abandon_now, state)
            if gone:
                log.warning("%d online subject(s) abandoned (idle too long)", len(gone))
        except Exception as exc:   # a database that cannot be used now: the next sweep
            log.warning("abandonment sweep failed: %r", exc)


def create_app(settings: Settings = Settings(), *, on_ready=lambda: None) -> FastAPI:
    """The app for ``settings``. ``on_ready()`` is called once the server's parts are built
    (``lisc serve`` tunes the process there: :func:`app.cli.serve.tune_process`)."""
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        store = st.open_store(settings.db)
        # A lone server's runs still 'running' were cut off by its last stop. Among several
        # workers they may be another worker's live runs, or resumable ones whose worker
        # died: the subject's next connection continues them (app.routes.subject).
        recovered = [] if settings.worker else st.interrupt_running_runs(store=store)
        if not st.list_studies(store=store):
            # decided in the writers' transaction: workers starting at once create one study
            cfg = load_config(settings.study) if settings.study else StudyConfig()
            create_study(store=store, config=cfg, only_if_none=True,
                         config_toml=Path(settings.study).read_text() if settings.study else None)
        writer = SampleWriter.for_server(store)
        hub = None
        if settings.viewer:
            from .scene import ViewerHub
            hub = ViewerHub(settings.viewer_port, asyncio.get_running_loop())
        cluster = None
        if settings.worker:
            from .live.cluster import Cluster
            cluster = await asyncio.to_thread(Cluster, settings.db, settings.worker,
                                              loop=asyncio.get_running_loop())
        sessions = SessionManager(store, writer, settings, hub, cluster=cluster)
        sessions.bind(asyncio.get_running_loop())
        writer.on_fatal = lambda msg: sessions.call_soon(sessions.database_lost, msg)
        state = AppState(settings=settings, store=store, writer=writer, sessions=sessions,
                         viewer=hub, token=experimenter_token(settings), limiter=AuthLimiter(),
                         replays=None,
                         logins=ExperimenterSessions(settings.session_hours * 3600.0))
        if hub is not None:
            state.replays = Replays(store, hub, state.study)
            state.probes = Probes(hub)
        app.state.lisc = state
        if cluster is not None:
            from .controls import run_command
            relayed: set = set()   # the loop keeps only weak references to its tasks

            def on_command(*cmd):
                task = asyncio.get_running_loop().create_task(run_command(state, *cmd))
                relayed.add(task)
                task.add_done_callback(relayed.discard)
            cluster.start(states=sessions.live_states, on_lost=sessions.lease_lost,
                          on_renewed=sessions.leases_renewed, on_command=on_command)
        if recovered:
            log.warning("%d run(s) cut off by the last stop marked interrupted (kept with "
                        "their samples; the subjects repeat them)", len(recovered))
        on_ready()
        sessions.gc.reset()
        sweeper = asyncio.get_running_loop().create_task(_sweep_abandoned(state))
        freezing = None
        if settings.freeze_survivors:
            from .gc_policy import SurvivorFreezer
            state.freezer = SurvivorFreezer(lambda: bool(sessions.snapshots))
            freezing = asyncio.get_running_loop().create_task(state.freezer.run())
        try:
            yield
        finally:
            sweeper.cancel()
            if freezing is not None:
                freezing.cancel()
            # Bounded whatever the database or the viewer's clients do: a SIGTERM ends the
            # process in well under 2 s (runs: 0.6 s, writer: 0.6 s, viewer: 0.3 s).
            await sessions.shutdown(timeout=0.6)
            if state.replays is not None:
                state.replays.close_all()
                state.probes.close_all()
            await asyncio.to_thread(writer.close, 0.6)
            if cluster is not None:   # after the samples are in: the next worker replays them
                await asyncio.to_thread(cluster.close)
            if hub is not None:
                t = threading.Thread(target=hub.stop, name="lisc-viewer-stop", daemon=True)
                t.start()
                await asyncio.to_thread(t.join, 0.3)
            store.close(timeout=0.2)

    # No /docs, /redoc or /openapi.json: the API's map is not for the network.
    app = FastAPI(title="lisc", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)
    # The one added last is outermost: the body limit acts before anything reads a body,
    # a cross-site state change is refused before any route runs, and every reply, the
    # middlewares' own 403/408/413 too, gets the security headers.
    app.add_middleware(SameOrigin)
    app.add_middleware(BodyLimit, max_body=settings.max_body, body_timeout=settings.body_timeout_s)
    app.add_middleware(SecurityHeaders)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        # FastAPI's own handler echoes each bad input back; a NaN in it made the reply
        # itself fail (500), and a huge field would come back whole. Say where and what.
        errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    # Locked by another program for longer than the busy timeout, read-only, full,
    # unreachable: the request can be repeated; nothing of it was half-written (each is one
    # transaction).
    async def _db_busy(request: Request, exc: Exception):
        return JSONResponse({"detail": f"the database cannot be used right now "
                                       f"({st.first_line(exc)}); "
                                       "try again in a moment"}, status_code=503)

    for driver_error in st.DRIVER_ERRORS:
        app.add_exception_handler(driver_error, _db_busy)

    # Errors are mapped here, one way for every route: an unknown id is 404, a request the
    # data or the protocol does not allow is 409 (the message says which).
    @app.exception_handler(st.NotFound)
    async def _not_found(request: Request, exc: st.NotFound):
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(st.StoreError)
    async def _store_error(request: Request, exc: st.StoreError):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(ProtocolError)
    async def _protocol_error(request: Request, exc: ProtocolError):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(NoActiveRun)
    async def _no_active_run(request: Request, exc: NoActiveRun):
        return JSONResponse({"detail": "no active run"}, status_code=409)

    app.include_router(status.router)
    app.include_router(viewer.router)
    app.include_router(subject.router)
    app.include_router(join.router)
    app.include_router(experimenter.router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
