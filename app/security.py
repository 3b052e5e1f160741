"""Response headers for every page, and the access log's redaction of tokens.

Every response gets a strict Content-Security-Policy (scripts and styles from this app only,
no inline script, framed only by this app), ``X-Content-Type-Options: nosniff`` and
``Referrer-Policy: no-referrer``. viser's client page (``/viewer/``) is a prebuilt bundle
with an inline script, WebAssembly and blob workers: it gets a policy that allows exactly
those, still framed only by this app; nothing a subject, a config or an experimenter
writes is ever shown in it.
"""
from __future__ import annotations

import logging
import re

__all__ = ["SecurityHeaders", "RedactTokens", "CSP_PAGES", "CSP_VIEWER", "log_config"]

CSP_PAGES = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
             "connect-src 'self'; frame-src 'self'; frame-ancestors 'self'; base-uri 'none'; "
             "form-action 'self'; object-src 'none'")
# viser's client (a compressed single-file bundle, unpacked into a blob: script) evaluates a
# string once at every load, and without 'unsafe-eval' that throws a CSP error in the page
# (issue 26 §10). Its frame already needs 'unsafe-inline' for its loader, so 'unsafe-eval'
# here widens little; the subject's own page keeps CSP_PAGES, with neither.
CSP_VIEWER = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' "
              "'wasm-unsafe-eval' blob:; "
              "worker-src 'self' blob:; style-src 'self' 'unsafe-inline'; "
              "img-src 'self' data: blob:; font-src 'self' data:; "
              "connect-src 'self' data: blob:; frame-ancestors 'self'; base-uri 'none'; "
              "form-action 'none'; object-src 'none'")


class SecurityHeaders:
    """ASGI middleware adding the headers above to every HTTP response."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        csp = (CSP_VIEWER if scope.get("path", "").startswith("/viewer/") else CSP_PAGES).encode()

        async def with_headers(msg):
            if msg["type"] == "http.response.start":
                headers = [h for h in msg.get("headers", [])
                           if h[0].lower() not in (b"content-security-policy",
                                                   b"x-content-type-options",
                                                   b"referrer-policy")]
                headers += [(b"content-security-policy", csp),
                            (b"x-content-type-options", b"nosniff"),
                            (b"referrer-policy", b"no-referrer")]
                msg = {**msg, "headers": headers}
            await send(msg)
        await self.app(scope, receive, with_headers)


_TOKEN_IN_PATH = re.compile(r"(/(?:s|ws/s|api/s|v|join)/)[A-Za-z0-9_\-]{8,}")
# an enrolment link's query holds the participant's platform id (personal data)
_JOIN_QUERY = re.compile(r"(/join/[^?\s\"']*\?)[^\s\"']+")
_TOKEN_IN_QUERY = re.compile(r"(token=)[^&\s\"']+")
# websockets' debug log shows frames: the viewer key travels as {"type":"viewer","key":…}
_TOKEN_IN_JSON = re.compile(r"(\"(?:key|token|viewer_key)\"\s*:\s*\")[^\"]+")


def redact(text: str) -> str:
    """A log line with subject tokens, viewer keys and ``token=`` values replaced."""
    text = _JOIN_QUERY.sub(r"\1<redacted>", text)
    text = _TOKEN_IN_PATH.sub(r"\1<redacted>", text)
    text = _TOKEN_IN_JSON.sub(r"\1<redacted>", text)
    return _TOKEN_IN_QUERY.sub(r"\1<redacted>", text)


class RedactTokens(logging.Filter):
    """For uvicorn's access log (and any other): tokens never reach a log."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == "uvicorn.access" and isinstance(record.args, tuple):
            # its formatter reads the arguments themselves (client, method, path …)
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
            return True
        # Everything else is redacted as the line it makes: websockets' debug lines format
        # frame objects, whose text (a viewer key in a JSON message) is no string argument.
        try:
            text = record.getMessage()
        except Exception:   # a record that cannot format: its template, redacted
            text = str(record.msg)
        record.msg, record.args = redact(text), ()
        return True


def log_config(level: str = "warning") -> dict:
    """uvicorn's logging config with :class:`RedactTokens` on every handler it installs.

    A filter on the access logger alone left ``uvicorn.error``'s lines (``WebSocket
    /ws/s/<subject token>``, ``/v/<viewer key>`` at level info) unredacted (issue 22 §5);
    a filter on a handler sees every record that handler writes, whichever logger made it.
    The ``lisc`` and ``websockets`` loggers write through the same redacting handler.
    """
    import copy
    from uvicorn.config import LOGGING_CONFIG
    cfg = copy.deepcopy(LOGGING_CONFIG)
    cfg["filters"] = {"redact": {"()": "app.security.RedactTokens"}}
    for h in cfg["handlers"].values():
        h["filters"] = ["redact"]
    lvl = level.upper()
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        cfg["loggers"].setdefault(name, {})["level"] = lvl
    for name in ("lisc", "websockets"):
        cfg["loggers"][name] = {"handlers": ["default"], "level": lvl, "propagate": False}
    return cfg
