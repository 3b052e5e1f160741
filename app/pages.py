"""Where the browser pages are. In the repository they are the top-level ``static/`` folder
(plain JS and CSS, no build step); a built package carries the same files as ``app/static``
(``pyproject.toml`` maps the folder into the ``app`` package), so a wheel install serves the
pages as an editable one does."""
from pathlib import Path

__all__ = ["STATIC"]

_HERE = Path(__file__).resolve().parent
#: the installed package's copy first, else the source folder beside the package
STATIC = next((p for p in (_HERE / "static", _HERE.parent / "static") if p.is_dir()),
              _HERE / "static")
