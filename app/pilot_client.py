"""``lisc pilot --server URL``: a cohort of virtual subjects driving a real lisc server through
its HTTP API and the subject websocket, as people's pages do (a load or soak test made of
virtual people).

Each virtual subject is enrolled by the experimenter API and then lives its whole session as
a :class:`~app.bot.SubjectBot` over the network (consent, instructions, every drive in real
time, every questionnaire, the final notes), ``concurrency`` of them at a time.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from study.simulation.virtual_subject import draw_cohort

from .bot import BotError, OverNetwork, SubjectBot, expect_ok

__all__ = ["ServerPilotError", "run_server_pilot"]


class ServerPilotError(RuntimeError):
    """The server refused or failed a step (the message names it)."""


def _experimenter(net: OverNetwork, method: str, path: str, body=None):
    try:
        return expect_ok(net, method, path, body)
    except BotError as exc:
        raise ServerPilotError(str(exc)) from None


def run_server_pilot(base: str, *, token: str, n_subjects: int, study_id: int | None = None,
                     seed: int = 0, prefix: str = "S", concurrency: int = 50,
                     join: bool = False) -> dict:
    """Drive ``n_subjects`` virtual subjects through the server at ``base``; returns
    ``{"subjects": [...], "errors": [...], "elapsed_s", "study_id"}``.

    With ``join`` they come as an online study's participants do: each opens the study's
    enrolment link with a participant id of its own (``<prefix>-<seed>-<i>``), all at once,
    and follows the redirect to its subject link (``"joined"``: the ids and their tokens)."""
    x = OverNetwork(base, token=token)
    if study_id is None:
        studies = _experimenter(x, "GET", "/api/x/studies")
        if not studies:
            raise ServerPilotError("the server has no study")
        study_id = studies[-1]["id"]
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    if join:
        return _join_pilot(base, x, study_id, n_subjects, rng, seed, prefix, concurrency, t0)
    bots = []
    for i, traits in enumerate(draw_cohort(n_subjects, rng)):
        row = _experimenter(x, "POST", f"/api/x/studies/{study_id}/subjects",
                            {"code": f"{prefix}{i + 1:03d}"})
        # the subject's side carries no experimenter token
        bots.append(SubjectBot(OverNetwork(base), row["link"].rsplit("/", 1)[-1],
                               traits=traits, leniency=float(rng.normal()),
                               rng=np.random.default_rng([seed, i]), code=row["code"]))

    def one(bot):
        try:
            return bot.run_session(checks=False)
        except Exception as exc:   # reported per subject; the others go on
            return exc
    with ThreadPoolExecutor(max(1, min(concurrency, len(bots))),
                            thread_name_prefix="lisc-pilot") as pool:
        res = list(pool.map(one, bots))
    return {"subjects": [r for r in res if isinstance(r, dict)],
            "errors": [repr(r) for r in res if not isinstance(r, dict)],
            "elapsed_s": time.perf_counter() - t0, "study_id": study_id}


def _join_pilot(base, x, study_id, n_subjects, rng, seed, prefix, concurrency, t0) -> dict:
    link = _experimenter(x, "GET", f"/api/x/studies/{study_id}/join-link")
    if not link["open"] or not link["path"]:
        raise ServerPilotError(f"study {study_id} has no enrolment link (its config needs "
                               "[enrolment] open = true, and the dashboard's Make the link)")
    cohort = list(enumerate(draw_cohort(n_subjects, rng)))

    def one(item):
        i, traits = item
        pid = f"{prefix}-{seed}-{i + 1}"
        try:
            net = OverNetwork(base)
            status, where = net.redirect(f"{link['path']}?{link['id_param']}={pid}")
            if status != 303 or not where or not where.startswith("/s/"):
                raise BotError(f"the enrolment link answered {status} for {pid}")
            bot = SubjectBot(net, where.rsplit("/", 1)[-1], traits=traits,
                             leniency=float(np.random.default_rng([seed, i]).normal()),
                             rng=np.random.default_rng([seed, i]), code=pid)
            return {**bot.run_session(checks=False), "participant": pid,
                    "token": bot.token}
        except Exception as exc:   # reported per subject; the others go on
            return exc
    with ThreadPoolExecutor(max(1, min(concurrency, n_subjects)),
                            thread_name_prefix="lisc-pilot") as pool:
        res = list(pool.map(one, cohort))
    return {"subjects": [r for r in res if isinstance(r, dict)],
            "errors": [repr(r) for r in res if not isinstance(r, dict)],
            "elapsed_s": time.perf_counter() - t0, "study_id": study_id}
