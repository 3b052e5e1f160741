"""Dependencies: the server's state and its parts (settings, store, writer, live runs,
replays), experimenter authentication. Routes take these, never ``request.app.state``; a
test swaps any of them with ``app.dependency_overrides``."""
from __future__ import annotations

import asyncio
import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from starlette.requests import HTTPConnection

from study.storage import Store
from study.storage.writer import SampleWriter

from .auth import SESSION_COOKIE
from .config import Settings
from .live import SessionManager
from .replay import Replays
from .state import AppState

__all__ = ["get_state", "StateDep", "StoreDep", "SettingsDep", "WriterDep", "SessionsDep",
           "ReplaysDep", "RowId", "require_experimenter", "ExperimenterDep",
           "check_token", "bearer_token", "has_session"]


def get_state(conn: HTTPConnection) -> AppState:
    """The running server's :class:`AppState` (for HTTP requests and websockets alike)."""
    return conn.app.state.lisc


StateDep = Annotated[AppState, Depends(get_state)]


def get_store(state: StateDep) -> Store:
    return state.store


def get_settings(state: StateDep) -> Settings:
    return state.settings


def get_writer(state: StateDep) -> SampleWriter:
    return state.writer


def get_sessions(state: StateDep) -> SessionManager:
    return state.sessions


def get_replays(state: StateDep) -> Replays:
    if state.replays is None:
        raise HTTPException(409, "the viewer is disabled on this server")
    return state.replays


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
WriterDep = Annotated[SampleWriter, Depends(get_writer)]
SessionsDep = Annotated[SessionManager, Depends(get_sessions)]
ReplaysDep = Annotated[Replays, Depends(get_replays)]

#: A row id in a path: SQLite's integers end at 2**63 - 1 (larger ones raised a 500).
RowId = Annotated[int, Path(ge=1, le=2**63 - 1)]


def check_token(state, request: Request, given: str | None) -> float | None:
    """None if ``given`` is the experimenter token; else the backoff (s) before refusing."""
    ok = given is not None and hmac.compare_digest(given.encode(), state.token.encode())
    if ok:
        return None
    if given is None:
        return 0.0
    addr = request.client.host if request.client else "?"
    return state.limiter.fail(addr)


def bearer_token(request: Request) -> str | None:
    """The experimenter token from ``Authorization: Bearer …`` (API clients)."""
    auth = request.headers.get("authorization", "")
    return auth[7:] if auth.lower().startswith("bearer ") else None


def has_session(state, request: Request) -> bool:
    """Whether the request carries the cookie of an open experimenter session."""
    return state.logins.valid(request.cookies.get(SESSION_COOKIE))


async def require_experimenter(request: Request, state: StateDep) -> None:
    """An open session's cookie, or the experimenter token as a bearer header; a wrong
    token waits out its backoff on the loop (no thread is held) and gets 401."""
    given = bearer_token(request)
    if given is None and has_session(state, request):
        return
    wait = check_token(state, request, given)
    if wait is not None:
        if wait > 0:
            await asyncio.sleep(wait)
        raise HTTPException(401, "experimenter token required (log in at /login)")


ExperimenterDep = Annotated[None, Depends(require_experimenter)]
