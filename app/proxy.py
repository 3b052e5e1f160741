"""The reverse proxy in front of several workers (issue 23 §4): nginx's configuration,
rendered from :file:`app/deploy/nginx.conf.j2` (``lisc proxy-config``)."""
from __future__ import annotations

import re
from pathlib import Path

import jinja2

__all__ = ["nginx_config", "parse_address", "ProxyConfigError"]

_TEMPLATES = Path(__file__).parent / "deploy"
_ADDRESS = re.compile(r"(?P<host>[A-Za-z0-9.-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})")


class ProxyConfigError(ValueError):
    """A value that cannot go into the proxy's configuration (the message names it)."""


def parse_address(text: str, field: str) -> str:
    """``host:port`` checked for the configuration (a name, an IPv4 or a bracketed IPv6
    address, and a port 1–65535); ``field`` names the option in the error."""
    m = _ADDRESS.fullmatch(text.strip())
    if m is None or not 1 <= int(m["port"]) <= 65535:
        raise ProxyConfigError(f"{field}: expected host:port (e.g. 127.0.0.1:8001), "
                               f"got {text!r}")
    return f"{m['host']}:{int(m['port'])}"


def _path(text: str, field: str) -> str:
    if not Path(text).is_absolute() or re.search(r"[\s;{}'\"$#]", text):
        raise ProxyConfigError(f"{field}: expected an absolute path without spaces or any "
                               f"of ;{{}}'\"$#, got {text!r}")
    return text


def nginx_config(*, listen: str, workers: list[str], prefix: str,
                 max_body: int = 1 << 20, connections: int = 4096,
                 fail_timeout_s: int = 5, tls_cert: str | None = None,
                 tls_key: str | None = None) -> str:
    """nginx's configuration for ``workers`` (``host:port`` of each ``lisc serve --worker``)
    behind ``listen`` (``host:port``; HTTPS with ``tls_cert`` and ``tls_key``, PEM files),
    with its pid and temporary files under ``prefix`` (an absolute folder)."""
    if not workers:
        raise ProxyConfigError("--worker: give at least one worker's host:port")
    ws = [parse_address(w, "--worker") for w in workers]
    if len(set(ws)) != len(ws):
        raise ProxyConfigError("--worker: a worker is named twice")
    _path(prefix, "--prefix")
    if (tls_cert is None) != (tls_key is None):
        raise ProxyConfigError("--tls-cert: --tls-cert and --tls-key go together")
    if tls_cert is not None:
        _path(tls_cert, "--tls-cert")
        _path(tls_key, "--tls-key")
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(_TEMPLATES), autoescape=False,
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    return env.get_template("nginx.conf.j2").render(
        listen=parse_address(listen, "--listen"), workers=ws, prefix=prefix.rstrip("/"),
        max_body=int(max_body), connections=int(connections),
        fail_timeout_s=int(fail_timeout_s), tls_cert=tls_cert, tls_key=tls_key)
