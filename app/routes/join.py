"""An online study's public enrolment link, ``/join/<key>`` (issue 24 §1): whoever opens it
is enrolled through the same allocation as the dashboard's Add subject and sent on to their
own subject link; the recruitment platform's participant id (a query parameter the study
config names) brings a returning person back to their own session, never to a second
allocation. Every answer other than the redirect is a page that says what happened.

Nothing here names a condition; the participant id is never shown or logged (the access
log's lines of ``/join/…`` are redacted, query included).
"""
from __future__ import annotations

from pathlib import Path

import jinja2
from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from study import storage as st
from study.protocol.enrolment import participant_id_problem
from study.protocol.service import join

from ..deps import StateDep

router = APIRouter()

_PAGES = jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).parent.parent /
                                                           "templates"),
                            autoescape=True, undefined=jinja2.StrictUndefined)


def message_page(status: int, page_id: str, title: str, *paragraphs: str,
                 link: str | None = None, link_text: str = "") -> HTMLResponse:
    """A page that says what happened (autoescaped: no text becomes markup)."""
    html = _PAGES.get_template("message.html").render(
        page_id=page_id, title=title, paragraphs=paragraphs, link=link, link_text=link_text)
    return HTMLResponse(html, status_code=status, headers={"Cache-Control": "no-store"})


def _unknown() -> HTMLResponse:
    return message_page(404, "unknown-link", "This link does not work",
                        "The address may be incomplete or mistyped, or the study has moved "
                        "to a new link. Please open the study again from where you found it.")


@router.get("/join/{key}", include_in_schema=False)
def join_link(key: str, request: Request, state: StateDep):
    row = st.study_by_join_key(store=state.store, key=key) if 16 <= len(key) <= 100 else None
    if row is None:
        return _unknown()
    study = state.study(row.id)
    e = study.config.enrolment
    if not e.open:
        return _unknown()
    q = request.query_params
    pid = q.get(e.id_param) or None
    problem = participant_id_problem(pid, e.id_param) if (e.require_id or pid) else None
    if problem is not None:
        return message_page(400, "join-missing-id", "Your participant id is missing",
                            problem)
    params = {k: q[k][:200] for k in e.keep_params if k in q}
    try:
        subject, _ = join(store=state.store, study=study, participant_id=pid, params=params)
    except st.LinkClosed:
        return message_page(410, "join-closed", "This study is full",
                            "Thank you for your interest: enough people have taken part "
                            "already, so the study takes no one new.",
                            link=e.no_code_url, link_text="Back to the study platform")
    if subject.abandoned_at is not None:
        minutes = f"{e.abandon_after_min:.0f}"
        return message_page(410, "join-abandoned", "This session has ended",
                            f"It was left without activity for more than {minutes} minutes, "
                            "so its place went to someone else and it cannot be continued. "
                            "Thank you for the time you gave.",
                            link=e.no_code_url, link_text="Back to the study platform")
    if subject.withdrawn:
        return message_page(410, "join-withdrawn", "You have left this study",
                            "Your session was ended, so it cannot be continued. Thank you "
                            "for the time you gave.",
                            link=e.no_code_url, link_text="Back to the study platform")
    return RedirectResponse(f"/s/{subject.token}", status_code=303,
                            headers={"Cache-Control": "no-store"})
