"""What every ``lisc`` command shares: the one-line error, the argument validators, the
file helpers and the progress bar."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.errors import CLIError

__all__ = ["CLIError", "Parser", "positive_int", "positive_float", "at_least", "share",
           "load_json", "write_text", "existing_store", "progress", "controller_set"]


class Parser(argparse.ArgumentParser):
    """argparse with the CLI's one-line errors: ``lisc: error: argument --x: …`` and exit
    code 2 (argparse's own prints its usage block first). An unknown flag is named as such,
    by the command it was given to (argparse reports a missing required option first:
    ``--outt x`` said "--out is required")."""

    def parse_known_args(self, args=None, namespace=None):
        self._given = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def unknown_options(self) -> list:
        """The flags given to this parser that none of its options starts with."""
        known = list(self._option_string_actions)
        out = []
        for a in getattr(self, "_given", []):
            flag = a.split("=", 1)[0]
            if (flag.startswith("--") or (len(flag) == 2 and flag[0] == "-" and
                                          flag[1].isalpha())) and \
                    not any(k.startswith(flag) for k in known):
                out.append(flag)
        return out

    def error(self, message):
        unknown = self.unknown_options()
        if unknown and "required" in message:
            message = f"unrecognized arguments: {' '.join(unknown)}"
        self.exit(2, f"lisc: error: {message} (see `{self.prog} --help`)\n")


def _number(cast, text: str, what: str, ok) -> float:
    try:
        x = cast(text)
    except ValueError:
        x = None
    if x is None or not ok(x):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return x


def positive_int(text: str) -> int:
    """A whole number ≥ 1 (argparse ``type=``)."""
    return _number(int, text, "a whole number >= 1", lambda n: n >= 1)


def at_least(low: int):
    """A whole number ≥ ``low`` (argparse ``type=``)."""
    def check(text: str) -> int:
        return _number(int, text, f"a whole number >= {low}", lambda n: n >= low)
    check.__name__ = f"at_least_{low}"
    return check


def positive_float(text: str) -> float:
    """A finite number > 0 (argparse ``type=``)."""
    return _number(float, text, "a positive number", lambda x: 0 < x < float("inf"))


def share(text: str) -> float:
    """A proportion in [0, 1] (argparse ``type=``)."""
    return _number(float, text, "a share between 0 and 1", lambda x: 0 <= x <= 1)


def load_json(path, option: str):
    """The JSON at ``path``; any failure is a one-line error naming ``option``."""
    from study.protocol.files import load_document
    return load_document(path, what=f"{option}: file", error=CLIError)


def write_text(path, text: str, option: str) -> Path:
    """Write ``text`` at ``path`` (its folder is made); a failure names ``option``."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    except OSError as exc:
        raise CLIError(f"{option}: cannot write {p}: {exc.strerror or exc}") from None
    return p


def existing_store(path, option: str = "--db"):
    """An existing study database (never creates one at a mistyped path)."""
    from study.storage import StoreError, database_problem, open_store
    problem = database_problem(path)
    if problem is not None:
        raise CLIError(f"{option}: {problem}")
    try:
        return open_store(path)
    except StoreError as exc:
        raise CLIError(f"{option}: {exc}") from None


def controller_set(args):
    """``(ControllerSet, VMParams)`` of ``--design`` (default: the published set)."""
    from study.protocol.designs import DesignFileError, load_controller_set
    try:
        return load_controller_set(args.design)
    except DesignFileError as exc:
        raise CLIError(f"--design: {exc}") from None


def progress(args):
    """A ``(done, total)`` callback drawing a tqdm bar of runs on stderr (none with --json);
    ``.close()`` ends it."""
    from tqdm import tqdm
    bar = None

    def cb(done, total):
        nonlocal bar
        if args.json:
            return
        if bar is None:
            bar = tqdm(total=total, unit="run", file=sys.stderr, leave=False, dynamic_ncols=True)
        bar.update(done - bar.n)

    def close():
        if bar is not None:
            bar.close()
    cb.close = close
    return cb
