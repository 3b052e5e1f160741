"""Dependencies: settings, the store, the session manager, experimenter authentication."""
from __future__ import annotations

import hmac
import time
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request

from study.store import Store

from .config import Settings

__all__ = ["get_state", "StoreDep", "RowId", "require_experimenter", "ExperimenterDep", "AuthLimiter"]


def get_state(request: Request):
    return request.app.state.lisc


def get_store(request: Request) -> Store:
    return request.app.state.lisc.store


StoreDep = Annotated[Store, Depends(get_store)]

#: A row id in a path: SQLite's integers end at 2**63 - 1 (larger ones raised a 500).
RowId = Annotated[int, Path(ge=1, le=2**63 - 1)]


class AuthLimiter:
    """Failed token attempts per client address: 10 per minute, then 429 (brute force)."""

    def __init__(self, limit: int = 10, window: float = 60.0):
        self.limit, self.window = limit, window
        self.fails: dict = {}

    def blocked(self, addr: str) -> bool:
        now = time.monotonic()
        hits = [t for t in self.fails.get(addr, []) if now - t < self.window]
        self.fails[addr] = hits
        return len(hits) >= self.limit

    def fail(self, addr: str) -> None:
        self.fails.setdefault(addr, []).append(time.monotonic())


def check_token(state, request: Request, given: str | None) -> bool:
    addr = request.client.host if request.client else "?"
    if state.limiter.blocked(addr):
        raise HTTPException(429, "too many failed attempts; wait a minute")
    ok = given is not None and hmac.compare_digest(given.encode(), state.token.encode())
    if not ok and given is not None:
        state.limiter.fail(addr)
    return ok


def require_experimenter(request: Request) -> None:
    """The experimenter token from ``Authorization: Bearer …`` or the login cookie."""
    state = request.app.state.lisc
    auth = request.headers.get("authorization", "")
    given = auth[7:] if auth.lower().startswith("bearer ") else request.cookies.get("lisc_token")
    if not check_token(state, request, given):
        raise HTTPException(401, "experimenter token required (log in at /login)")


ExperimenterDep = Annotated[None, Depends(require_experimenter)]
