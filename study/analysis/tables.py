"""The study's runs as one table (pandas): what the export writes as runs.csv and what the
report's data quality and mixed model read."""
from __future__ import annotations

import datetime

import numpy as np

from study import storage as st
from study.protocol.runs import RunKind, RunStatus, controller_of, label_of

__all__ = ["runs_frame", "counted_runs", "iso_utc", "RUN_COLUMNS", "PRACTICE", "run_condition"]

#: The condition column's value for the familiarisation (free practice; it runs NC).
PRACTICE = "practice"


def run_condition(run) -> tuple:
    """``(condition, controller)`` of a run row as the tables write them: a familiarisation
    is ``(practice, NC)``, a trial run ``(its condition, its condition)``."""
    ctrl = controller_of(run.condition)
    return (PRACTICE if run.kind == RunKind.FAMILIARISATION else ctrl), ctrl

RUN_COLUMNS = ("run_id", "subject", "kind", "condition", "controller", "label", "period",
               "position",
               "trajectory", "step", "attempt", "status", "counted", "reason", "n_samples",
               "stale_fraction", "rmse", "started_at", "ended_at", *st.RUN_QUALITY)


def iso_utc(t):
    """A Unix time as ISO 8601 in UTC (milliseconds), None for none."""
    if t is None or (isinstance(t, float) and not np.isfinite(t)):
        return None
    return datetime.datetime.fromtimestamp(float(t), tz=datetime.timezone.utc).isoformat(
        timespec="milliseconds")


def counted_runs(runs) -> set:
    """Ids of the attempts the analysis uses: the latest complete trial attempt of each
    subject, condition and trajectory (the highest ``attempt`` of each group)."""
    import pandas as pd
    done = pd.DataFrame([(r.id, r.subject_id, r.condition, r.trajectory, r.attempt)
                         for r in runs if r.kind == RunKind.TRIAL and r.status == RunStatus.COMPLETE],
                        columns=["id", "subject_id", "condition", "trajectory", "attempt"])
    if done.empty:
        return set()
    latest = done.groupby(["subject_id", "condition", "trajectory"])["attempt"].idxmax()
    return {int(i) for i in done.loc[latest, "id"]}


def runs_frame(*, store: st.Store, study_id: int):
    """One row per run attempt (columns :data:`RUN_COLUMNS`). Familiarisation is condition
    ``practice`` (so that ``condition == "NC"`` selects NC's trial runs only), with the
    controller it ran in ``controller`` (NC, free practice), the label "Practice" and period 0;
    ``period`` is the condition's position in the subject's order, ``position`` the run's
    within it."""
    import pandas as pd
    subjects = {s.id: s for s in st.list_subjects(store=store, study_id=study_id)}
    runs = st.list_runs(store=store, study_id=study_id)
    counted = counted_runs(runs)
    rows = []
    for r in runs:
        s = subjects[r.subject_id]
        order = s.order
        labels = s.labels
        trajs = s.trajectories
        fam = r.kind == RunKind.FAMILIARISATION
        condition, cond = run_condition(r)
        n = r.n_samples or 0
        rows.append({
            "run_id": r.id, "subject": r.subject_code, "kind": r.kind,
            "condition": condition, "controller": cond,
            "label": label_of(r.condition, labels),
            "period": 0 if fam else order.index(cond) + 1,
            "position": 1 if fam else trajs.get(cond, []).index(r.trajectory) + 1,
            "trajectory": r.trajectory, "step": r.step, "attempt": r.attempt,
            "status": r.status, "counted": r.id in counted, "reason": r.reason,
            "n_samples": n, "stale_fraction": (r.stale_samples or 0) / n if n else None,
            "rmse": r.rmse, "started_at": iso_utc(r.started_at),
            "ended_at": iso_utc(r.ended_at), **r.quality()})
    df = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    # On a study without runs the columns have no type; an untyped empty "counted" made
    # ``runs[runs["counted"]]`` select columns, not rows (issue 22 §11).
    return df.astype({"counted": bool})
