"""The experimenter's sessions and the same-origin rule for every request that changes state.

The dashboard's cookie used to hold the experimenter token itself, so logging out revoked
nothing: the same value kept working (issue 22 §4). Now logging in (with the token) opens a
server-side session and the cookie carries only its random id. Logout ends that session;
a restart of the server, and so ``lisc serve --rotate-token``, ends all of them. API clients
keep sending the token as ``Authorization: Bearer …``.

SameSite=Strict does not stop a page on another port of the same host (same site) from
posting a form to the dashboard's routes (issue 22 §3). :class:`SameOrigin` refuses every
state-changing request under ``/api/x/`` and to ``/login`` and ``/logout`` whose ``Origin``
(or, when a browser sent none, ``Referer``) is not this app's own origin. A request with
neither header comes from a program (curl, ``lisc pilot --server``), which a foreign page
cannot make a browser send.
"""
from __future__ import annotations

import json
import secrets
import time
from urllib.parse import urlsplit

__all__ = ["ExperimenterSessions", "SameOrigin", "SESSION_COOKIE", "AuthLimiter"]

SESSION_COOKIE = "lisc_session"


class ExperimenterSessions:
    """Server-side sessions: random ids with an expiry (``ttl_s`` seconds after login).

    Only a holder of the experimenter token can open one, so their number is bounded by
    logins; expired ones are dropped whenever a session is opened or checked.
    """

    def __init__(self, ttl_s: float = 12 * 3600.0, *, clock=time.monotonic):
        if not ttl_s > 0:
            raise ValueError("session lifetime must be positive")
        self.ttl_s = float(ttl_s)
        self._clock = clock
        self._expiry: dict[str, float] = {}

    def open(self) -> str:
        self._prune()
        sid = secrets.token_urlsafe(32)
        self._expiry[sid] = self._clock() + self.ttl_s
        return sid

    def valid(self, sid: str | None) -> bool:
        if not sid:
            return False
        exp = self._expiry.get(sid)
        if exp is None:
            return False
        if exp <= self._clock():
            del self._expiry[sid]
            return False
        return True

    def close(self, sid: str | None) -> bool:
        """End one session; whether it was open."""
        return self._expiry.pop(sid, None) is not None if sid else False

    def close_all(self) -> int:
        n = len(self._expiry)
        self._expiry.clear()
        return n

    def __len__(self) -> int:
        self._prune()
        return len(self._expiry)

    def _prune(self) -> None:
        now = self._clock()
        for sid in [s for s, e in self._expiry.items() if e <= now]:
            del self._expiry[sid]


_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def _guarded(path: str) -> bool:
    return path.startswith("/api/x/") or path in ("/login", "/logout")


def _origin_of(url: str) -> str | None:
    try:
        u = urlsplit(url)
    except ValueError:
        return None
    if not u.scheme or not u.netloc:
        return None
    return f"{u.scheme}://{u.netloc}".lower()


def own_origin(scope) -> str:
    """``scheme://host[:port]`` as this request reached the app (its Host header; behind a
    proxy, uvicorn's ``--forwarded-allow-ips`` gives the scheme the client used)."""
    host = ""
    for name, value in scope.get("headers", ()):
        if name == b"host":
            host = value.decode("latin-1")
            break
    scheme = scope.get("scheme", "http")
    default = {"http": ":80", "https": ":443"}.get(scheme, "")
    if default and host.endswith(default):
        host = host[: -len(default)]
    return f"{scheme}://{host}".lower()


def cross_origin_reason(scope) -> str | None:
    """Why this state-changing request is refused, or None to let it through."""
    if scope["type"] != "http" or scope.get("method", "GET") in _SAFE_METHODS \
            or not _guarded(scope.get("path", "")):
        return None
    origin = referer = None
    for name, value in scope.get("headers", ()):
        if name == b"origin":
            origin = value.decode("latin-1").strip()
        elif name == b"referer":
            referer = value.decode("latin-1").strip()
    mine = own_origin(scope)
    if origin is not None:
        if origin.lower() != mine:
            return f"cross-site request refused: Origin {origin[:100]!r} is not {mine}"
        return None
    if referer is not None:
        if _origin_of(referer) != mine:
            return "cross-site request refused: the Referer is not this app's own page"
    return None


class SameOrigin:
    """ASGI middleware: 403 with a one-line reason for a cross-origin state change."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        reason = cross_origin_reason(scope) if scope["type"] == "http" else None
        if reason is None:
            return await self.app(scope, receive, send)
        body = json.dumps({"detail": reason}).encode()
        await send({"type": "http.response.start", "status": 403,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class AuthLimiter:
    """Failed experimenter-token attempts per client address, for a backoff.

    Never a lockout: the right token is always accepted at once (a lockout let anyone on the
    same NAT or proxy keep the experimenter out). Past ``free`` failures within ``window``
    seconds, each further failure from that address is answered only after
    ``min(base · 2^(n − free − 1), cap)`` seconds (n failures so far); the token is 32 random
    bytes, so the backoff limits noise and load, not a realistic search.
    """

    def __init__(self, free: int = 10, window: float = 60.0, base: float = 0.05,
                 cap: float = 1.0):
        self.free, self.window, self.base, self.cap = free, window, base, cap
        self.fails: dict = {}

    def _recent(self, addr: str) -> list:
        now = time.monotonic()
        hits = [t for t in self.fails.get(addr, []) if now - t < self.window]
        if hits:
            self.fails[addr] = hits
        else:
            self.fails.pop(addr, None)   # bounded: addresses without recent failures go
        return hits

    def fail(self, addr: str) -> float:
        """Record a failure; the seconds to wait before answering it."""
        hits = self._recent(addr)
        hits.append(time.monotonic())
        self.fails[addr] = hits
        n = len(hits)
        return 0.0 if n <= self.free else min(self.base * 2 ** (n - self.free - 1), self.cap)
