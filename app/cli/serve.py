"""``lisc serve``: the web app. Everything that cannot work (a taken port, a design file
that does not load, a database that is someone else's) is refused with one line before the
server starts."""
from __future__ import annotations

import signal
from pathlib import Path

from .common import CLIError, positive_float, positive_int

__all__ = ["register", "tune_process"]


def cmd_serve(args) -> int:
    import uvicorn
    from app.config import Settings, experimenter_token, token_file
    from app.main import create_app
    from study.protocol.config import load_config
    from study.protocol.fields import ConfigError
    from study.protocol.designs import DesignFileError, load_controller_set
    cfg = None
    if args.study:
        try:
            cfg = load_config(args.study)
            load_controller_set(cfg.controllers, v=cfg.v)   # the design file must load now
        except ConfigError as exc:
            raise CLIError(f"--study: {exc}") from None
        except DesignFileError as exc:
            raise CLIError(f"--study {args.study}: controllers: {exc}") from None
    from study import storage as st
    if args.worker is not None and not st.is_url(args.db):
        raise CLIError("--worker: workers share a PostgreSQL database; give --db "
                       "postgresql://user@host:port/db (an SQLite file is one server's)")
    parent = Path(args.db).parent
    if not st.is_url(args.db) and parent.exists() and not parent.is_dir():
        raise CLIError(f"--db: {parent} is a file, not a folder; the database goes in a "
                         "folder (it is created if missing)")
    try:
        # Held until the process ends (the kernel, or PostgreSQL, drops it on kill -9): a
        # second server on the same database would mark this one's live runs interrupted.
        db_lock = st.lock_for_server(args.db, args.worker)
    except st.DatabaseInUse as exc:
        raise CLIError(str(exc)) from None
    except st.StoreError as exc:
        raise CLIError(f"--db: {exc}") from None
    except OSError as exc:
        raise CLIError(f"--db: cannot use {args.db}: {exc.strerror}") from None
    if (args.tls_cert is None) != (args.tls_key is None):
        raise CLIError("--tls-cert and --tls-key go together")
    for opt, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path is not None and not Path(path).is_file():
            raise CLIError(f"{opt}: no such file: {path}")
    _check_port_free(args.host, args.port)
    if not args.no_viewer:
        _check_port_free("127.0.0.1", args.viewer_port, option="--viewer-port")
    if cfg is not None:
        _check_same_study(args.db, args.study, cfg)
    settings = Settings(host=args.host, port=args.port, db=args.db, study=args.study,
                        viewer=not args.no_viewer, viewer_port=args.viewer_port,
                        countdown_s=args.countdown, state_every=args.state_every,
                        max_body=args.max_body, session_hours=args.session_hours,
                        worker=args.worker, freeze_survivors=True)
    try:
        token = experimenter_token(settings, rotate=args.rotate_token)
    except (ValueError, OSError) as exc:
        raise CLIError(str(exc)) from None
    shown = "localhost" if args.host in ("127.0.0.1", "0.0.0.0", "::") else args.host
    scheme = "https" if args.tls_cert else "http"
    print(f"lisc: dashboard {scheme}://{shown}:{args.port}/login?token={token}", flush=True)
    print(f"lisc: database {st.describe(args.db)} (token in {token_file(args.db)} "
          f"unless LISC_TOKEN is set)", flush=True)
    # uvicorn re-raises a captured SIGTERM after its graceful shutdown, with the handler
    # found at start: that one exits 0, so a stop that was asked for and done exits 0; a
    # SIGTERM before uvicorn has taken over (while the app starts) stops the start.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    # A SIGTERM waits at most 0.5 s for open connections before the app's own bounded
    # shutdown (the viewer's and subjects' sockets would otherwise hold it for seconds).
    from app.security import log_config
    # Forwarded headers (X-Forwarded-For, -Proto) only from the named proxy: trusting them
    # from anyone let a client pick the address the login backoff counts against.
    proxy = {"proxy_headers": bool(args.forwarded_allow_ips),
             "forwarded_allow_ips": args.forwarded_allow_ips or None}
    tls = {"ssl_certfile": args.tls_cert, "ssl_keyfile": args.tls_key} if args.tls_cert else {}
    from app.limits import ConnectionBook, guarded_protocol, raise_open_file_limit
    from app.security import CSP_PAGES
    before, after = raise_open_file_limit()
    # the database, viser, the sample writer and the subjects' websockets need descriptors
    # beside the HTTP connections the book keeps
    total = max(64, after - 256)
    print(f"lisc: open-file limit {after}" + (f" (raised from {before})" if after > before
                                               else "") +
          f"; at most {args.max_connections_per_client} HTTP connections per client address, "
          f"{total} in all (the oldest idle one makes room)", flush=True)
    book = ConnectionBook(per_client=args.max_connections_per_client, total=total)
    protocol = guarded_protocol(
        header_timeout=10.0, max_header=args.max_header, book=book,
        extra_headers=((b"content-security-policy", CSP_PAGES.encode()),
                       (b"x-content-type-options", b"nosniff"),
                       (b"referrer-policy", b"no-referrer")))
    uvicorn.run(create_app(settings, on_ready=tune_process), host=args.host, port=args.port,
                log_config=log_config(args.log_level), log_level=args.log_level,
                ws_max_size=65536, ws_per_message_deflate=False, timeout_graceful_shutdown=0.5,
                timeout_keep_alive=5, http=protocol, **proxy, **tls)
    db_lock.release()
    return 0


def tune_process() -> None:
    """Process-wide settings for a server whose event loop ticks every run at 25 Hz (called
    by the app once its parts are built)."""
    import gc
    import sys
    # Everything loaded so far lives as long as the server: keep it out of the GC's full
    # collections, whose pauses stop every run's loop (measured 150 ms at 300 sessions
    # before this and the per-tick buffers went).
    gc.collect()
    gc.freeze()
    # The sample writer and viser run in threads of this process; a thread holding the GIL
    # keeps the loop waiting up to the switch interval (default 5 ms).
    sys.setswitchinterval(0.001)


def worker_name(text: str) -> str:
    """A worker's name: 1–40 letters, digits, '.', '_' or '-' (it is shown on dashboards
    and in the audit log)."""
    import argparse
    import re
    if not re.fullmatch(r"[A-Za-z0-9._-]{1,40}", text):
        raise argparse.ArgumentTypeError("expected 1-40 letters, digits, '.', '_' or '-'")
    return text


def _exit_on_sigterm(*_) -> None:
    raise SystemExit(0)


def _check_same_study(db: str, path: str, cfg) -> None:
    """``--study`` names the study to create in a new database. On a database that already
    holds studies it must be one of them (the server would otherwise ignore it)."""

    from study import storage as st
    from study.protocol.config import StudyConfig
    if st.database_problem(db) is not None:
        return
    store = st.open_store(db)
    try:
        rows = st.list_studies(store=store)
    finally:
        store.close()
    if not rows:
        return
    for r in rows:
        if StudyConfig.from_dict(r.config) == cfg:
            print(f"lisc: --study {path} is study #{r.id} {r.name!r} in {st.describe(db)}",
                  flush=True)
            return
    last = rows[-1]
    raise CLIError(f"--study: {path} differs from the study already in {db} "
                     f"(#{last.id} {last.name!r}); use another --db for a new study, "
                     "or add it from the dashboard (New study)")


def _check_port_free(host: str, port: int, option: str = "--host/--port") -> None:
    """One line if the port is taken (before an address that would belong to nothing is
    printed)."""
    import errno
    import socket
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(fam, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError as exc:
        prefix = "" if option == "--host/--port" else f"{option}: "
        raise CLIError(f"{prefix}port {port} is in use" if exc.errno == errno.EADDRINUSE
                         else f"{option}: cannot listen on {host}:{port}: {exc.strerror}"
                         ) from None
    finally:
        s.close()


def cmd_proxy_config(args) -> int:
    from app.proxy import ProxyConfigError, nginx_config
    try:
        text = nginx_config(listen=args.listen, workers=args.worker,
                            prefix=str(Path(args.prefix).absolute()), max_body=args.max_body,
                            tls_cert=args.tls_cert and str(Path(args.tls_cert).absolute()),
                            tls_key=args.tls_key and str(Path(args.tls_key).absolute()))
    except ProxyConfigError as exc:
        raise CLIError(str(exc)) from None
    if args.out is None:
        print(text, end="")
    else:
        Path(args.out).write_text(text)
        print(f"lisc: wrote {args.out} (nginx -p {args.prefix} -c {Path(args.out).absolute()} "
              "-e stderr)")
    return 0


def register(sub) -> None:
    px = sub.add_parser("proxy-config", help="nginx's configuration for several workers "
                                             "(docs/deploy.md)")
    px.add_argument("--listen", default="0.0.0.0:8000", metavar="HOST:PORT",
                    help="where the proxy listens (the only port open to the network)")
    px.add_argument("--worker", action="append", required=True, metavar="HOST:PORT",
                    help="a `lisc serve --worker` address (repeat for each worker)")
    px.add_argument("--prefix", default="/var/lib/lisc-proxy", metavar="DIR",
                    help="nginx's folder for its pid and temporary files")
    px.add_argument("--max-body", type=positive_int, default=1 << 20, metavar="BYTES",
                    help="largest request body (the workers' --max-body)")
    px.add_argument("--tls-cert", default=None, metavar="PEM",
                    help="serve HTTPS with this certificate (the workers stay plain HTTP "
                         "on 127.0.0.1 or a private network)")
    px.add_argument("--tls-key", default=None, metavar="PEM", help="… and this private key")
    px.add_argument("--out", default=None, metavar="FILE", help="write here (default stdout)")
    px.set_defaults(fn=cmd_proxy_config)
    sv = sub.add_parser("serve", help="the web app: subject pages, dashboard, 3D view")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--db", default="data/lisc.db",
                    help="an SQLite file (default data/lisc.db) or postgresql://user@host:port/db")
    sv.add_argument("--study", default=None, help="study TOML to create if the db has none")
    sv.add_argument("--worker", default=None, type=worker_name, metavar="NAME",
                    help="run as the worker NAME among several on one PostgreSQL study "
                         "(each subject is driven by one worker at a time; docs/deploy.md)")
    sv.add_argument("--viewer-port", type=int, default=8081,
                    help="the 3D view's internal port, on 127.0.0.1 only (the app relays it)")
    sv.add_argument("--max-body", type=positive_int, default=1 << 20, metavar="BYTES",
                    help="largest HTTP request body (413 beyond; default 1 MiB)")
    sv.add_argument("--max-header", type=positive_int, default=64 * 1024, metavar="BYTES",
                    help="largest request line plus headers (431 beyond; default 64 KiB)")
    sv.add_argument("--max-connections-per-client", type=positive_int, default=256,
                    metavar="N", help="open HTTP connections per client address before its "
                                      "oldest idle one is closed (default 256; websockets "
                                      "do not count)")
    sv.add_argument("--forwarded-allow-ips", default=None, metavar="IPS",
                    help="trust X-Forwarded-* only from these proxy addresses (default: none)")
    sv.add_argument("--tls-cert", default=None, help="serve HTTPS with this certificate (PEM)")
    sv.add_argument("--tls-key", default=None, help="… and this private key (PEM)")
    sv.add_argument("--session-hours", type=positive_float, default=12.0, metavar="H",
                    help="an experimenter's login lasts this long (default 12)")
    sv.add_argument("--rotate-token", action="store_true",
                    help="replace the experimenter token (in lisc-token.txt) by a new one; "
                         "old links stop working (sessions end with every restart)")
    sv.add_argument("--log-level", default="warning",
                    choices=("critical", "error", "warning", "info", "debug"),
                    help="the server log's level (default warning; tokens are redacted at "
                         "every level)")
    sv.add_argument("--no-viewer", action="store_true", help="no 3D view (state only)")
    sv.add_argument("--countdown", type=float, default=3.0, help="seconds before each run")
    sv.add_argument("--state-every", type=positive_int, default=5, metavar="N",
                    help="send the subject's state every N ticks (default 5: 5 Hz)")
    sv.set_defaults(fn=cmd_serve)
