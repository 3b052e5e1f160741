"""The ``lisc`` command: a thin shell over library calls, one module per command family
(:mod:`.design`, :mod:`.simulate`, :mod:`.analysis`, :mod:`.serve`, :mod:`.db`; shared helpers in
:mod:`.common`).

Every failure a user can cause (a bad option, an unreadable or malformed file, a model with
no stabilising design) ends in one line ``lisc: error: …`` and exit code 2.
"""
from __future__ import annotations

import sys

from . import analysis, db, design, serve, simulate
from .common import CLIError, Parser
from .design import BLAS_THREADS

__all__ = ["main", "build_parser"]


def build_parser() -> Parser:
    p = Parser(prog="lisc", description="Limited information shared control: design, "
               "simulation and user studies.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for family in (design, serve, analysis, simulate, db):
        family.register(sub)
    p.commands = sub.choices
    return p


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:   # named by the command they were given to, not by `lisc` itself
            parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:     # --help, or a bad argument (one line already printed)
        return exc.code
    from controllers import DesignError
    from threadpoolctl import threadpool_limits
    try:
        # The matrices here are at most 9×9: BLAS threads only fight each other (and the
        # 25 Hz loop) over them; on 2 loaded cores they made `lisc design` 10× slower.
        with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
            return args.fn(args)
    except CLIError as exc:
        print(f"lisc: error: {exc}", file=sys.stderr)
        return 2
    except DesignError as exc:
        print(f"lisc: error: design failed: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lisc: interrupted", file=sys.stderr)
        return 130
