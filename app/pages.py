"""Where the browser pages are. In the repository they are the top-level ``static/`` folder
(plain JS and CSS, no build step); a built package carries the same files as ``app/static``
(``pyproject.toml`` maps the folder into the ``app`` package), so a wheel install serves the
pages as an editable one does."""
from pathlib import Path

import jinja2
from fastapi.responses import HTMLResponse

__all__ = ["STATIC", "message_page"]

_HERE = Path(__file__).resolve().parent
#: the installed package's copy first, else the source folder beside the package
STATIC = next((p for p in (_HERE / "static", _HERE.parent / "static") if p.is_dir()),
              _HERE / "static")


_PAGES = jinja2.Environment(loader=jinja2.FileSystemLoader(_HERE / "templates"),
                            autoescape=True, undefined=jinja2.StrictUndefined)


def message_page(status: int, page_id: str, title: str, *paragraphs: str,
                 link: str | None = None, link_text: str = "") -> HTMLResponse:
    """A page for a person that says what happened (an unknown link, a closed study, …):
    ``app/templates/message.html``, autoescaped, so no text becomes markup."""
    html = _PAGES.get_template("message.html").render(
        page_id=page_id, title=title, paragraphs=paragraphs, link=link, link_text=link_text)
    return HTMLResponse(html, status_code=status, headers={"Cache-Control": "no-store"})
