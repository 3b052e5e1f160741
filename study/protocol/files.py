"""Reading the documents a user hands in (study configs, design files, parameter files)
with one set of friendly errors: which file, and what is wrong with it."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

__all__ = ["load_document"]


def load_document(path, *, what: str, error: type[Exception], fmt: str = "json"):
    """The parsed content of the ``fmt`` ("json" or "toml") file at ``path``. Every failure
    is one ``error(message)`` naming ``what`` and the path: not found, a folder, unreadable,
    or not valid (with the parser's line)."""
    p = Path(path)
    toml = fmt == "toml"
    try:
        text = p.read_text()
        return tomllib.loads(text) if toml else json.loads(text)
    except FileNotFoundError:
        raise error(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a folder, not a file") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {path} is not valid TOML: {exc}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{what} {path} is not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{what} {path} unreadable: {getattr(exc, 'strerror', None) or exc}") from None
