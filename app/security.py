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

__all__ = ["SecurityHeaders", "RedactTokens", "CSP_PAGES", "CSP_VIEWER"]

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


_TOKEN_IN_PATH = re.compile(r"(/(?:s|ws/s|api/s|v)/)[A-Za-z0-9_\-]{8,}")
_TOKEN_IN_QUERY = re.compile(r"(token=)[^&\s\"']+")


def redact(text: str) -> str:
    """A log line with subject tokens, viewer keys and ``token=`` values replaced."""
    return _TOKEN_IN_QUERY.sub(r"\1<redacted>", _TOKEN_IN_PATH.sub(r"\1<redacted>", text))


class RedactTokens(logging.Filter):
    """For uvicorn's access log (and any other): tokens never reach a log."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.args:
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        return True
