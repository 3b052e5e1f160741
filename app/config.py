"""Server settings, built from the CLI options and the environment (``LISC_TOKEN``)."""
from __future__ import annotations

import dataclasses
import os
import secrets
from pathlib import Path

__all__ = ["Settings", "experimenter_token", "token_file"]


@dataclasses.dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    db: str = "data/lisc.db"
    study: str | None = None          # a study TOML to create at start if the db has none
    viewer: bool = True               # run the viser server (the 3D view)
    viewer_port: int = 8081           # viser moves to the next free port; read back with get_port()
    token: str | None = None          # experimenter token; None: LISC_TOKEN or the token file
    countdown_s: float = 3.0
    state_every: int = 5              # the HUD state every n ticks (5 Hz: a clock and a bar)
    max_messages_per_s: int = 250     # a subject socket sending more is closed (1008); the
                                      # page sends 30 input messages a second
    max_viewer_messages_per_s: int = 100  # a view's socket sending more is closed (1008);
                                          # viser's client sends its camera at most 50/s
    max_body: int = 1 << 20           # bytes of one HTTP request body (413 beyond)
    body_timeout_s: float = 10.0      # a body must arrive within this (408 beyond)
    session_hours: float = 12.0       # an experimenter's login lasts this long
    worker: str | None = None         # this server's name among several on one PostgreSQL
                                      # study (``--worker``); None: the database's one server
    freeze_survivors: bool = False    # the GC policy of app.gc_policy (``lisc serve``: on;
                                      # off where the app shares a process, as in tests)


def token_file(db: str) -> Path:
    """Where the experimenter token of a database is kept: beside an SQLite file; for a
    PostgreSQL URL, ``data/<database name>.lisc-token.txt``."""
    from study.storage import beside
    return beside(db, "lisc-token.txt")


def experimenter_token(settings: Settings, *, rotate: bool = False) -> str:
    """The experimenter token: settings, else ``LISC_TOKEN``, else a file beside the database
    (created with a fresh 32-byte random token, mode 0600, at first start; replaced by a
    fresh one with ``rotate``)."""
    if settings.token:
        if rotate:
            raise ValueError("--rotate-token: the token is given in the settings")
        return settings.token
    env = os.environ.get("LISC_TOKEN")
    if env:
        if rotate:
            raise ValueError("--rotate-token: the token comes from LISC_TOKEN; set a new "
                             "value there instead")
        if len(env) < 16:
            raise ValueError("LISC_TOKEN: expected at least 16 characters")
        return env
    path = token_file(settings.db)
    if path.is_file() and not rotate:
        tok = path.read_text().strip()
        if len(tok) >= 16:
            return tok
    path.parent.mkdir(parents=True, exist_ok=True)
    tok = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(tok + "\n")
    return tok
