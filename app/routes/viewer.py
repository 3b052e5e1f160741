"""viser's client, served by FastAPI from the installed viser package."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

router = APIRouter()


def _client_html() -> Path:
    import viser
    return Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"


@router.get("/viewer/", include_in_schema=False)
def viewer_client():
    p = _client_html()
    if not p.is_file():
        raise HTTPException(503, "the viser client build is missing from the viser package")
    return FileResponse(p, media_type="text/html", headers={"Cache-Control": "no-store"})
