"""``lisc export``: the study as CSV files (unblinded: experimenter side only)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

from . import store as st
from .analysis import analyze

__all__ = ["export_csv", "EXPORT_FILES", "safe_cell"]

EXPORT_FILES = ("samples.csv", "runs.csv", "questionnaires.csv", "subjects.csv", "results.csv")


#: A text cell starting with one of these is read as a formula by spreadsheet programs.
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def safe_cell(v):
    """OWASP's rule against CSV formula injection: a text cell that starts with ``=``,
    ``+``, ``-``, ``@``, a tab or a carriage return gets a leading ``'``; numbers (and
    None) are left as they are."""
    if isinstance(v, str) and v.startswith(FORMULA_START):
        return "'" + v
    return v


class _SafeWriter:
    """``csv.writer`` with :func:`safe_cell` applied to every cell."""

    def __init__(self, f):
        self._w = csv.writer(f)

    def writerow(self, row):
        self._w.writerow([safe_cell(v) for v in row])

    def writerows(self, rows):
        for r in rows:
            self.writerow(r)


README = """# lisc export

Files: subjects.csv, runs.csv (one row per attempt, with its data-quality columns),
questionnaires.csv, samples.csv (every tick of every run), results.csv (the analysis as
key,value rows).

Text cells: a text cell that begins with =, +, -, @, a tab or a carriage return is written
with a leading ' (apostrophe), so that a spreadsheet shows it as text instead of running it
as a formula (OWASP, CSV injection). Remove that one leading ' to get the text as entered.
Numbers are written as numbers.
"""


def _flatten(prefix, o, out):
    if isinstance(o, dict):
        for k, v in o.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(o, list) and all(not isinstance(v, (dict, list)) for v in o):
        out.append((prefix, json.dumps(o)))
    elif isinstance(o, list):
        for i, v in enumerate(o):
            _flatten(f"{prefix}[{i}]", v, out)
    else:
        out.append((prefix, o))


def export_csv(*, store: st.Store, out_dir, study_id: int | None = None) -> list:
    """Write the five CSV files into ``out_dir``; return their paths.

    results.csv holds the analysis flattened to ``key,value`` rows; if the data are too
    incomplete to test, it holds the reason instead.
    """
    studies = st.list_studies(store=store)
    if not studies:
        raise ValueError("the database holds no study")
    sid = study_id if study_id is not None else studies[-1]["id"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    subjects = {s["id"]: s for s in st.list_subjects(store=store, study_id=sid)}
    runs = st.list_runs(store=store, study_id=sid)
    paths = []

    p = out / "subjects.csv"
    with p.open("w", newline="") as f:
        w = _SafeWriter(f)
        w.writerow(["subject", "idx", "sequence_index", "order", "labels", "trajectories", "age",
                    "gender", "step", "final_notes", "created_at"])
        for s in subjects.values():
            w.writerow([s["code"], s["idx"], s["sequence_index"], " ".join(json.loads(s["order_json"])),
                        json.dumps(json.loads(s["labels_json"])), s["trajectories_json"],
                        s["age"], s["gender"], s["step"], s["final_notes"], s["created_at"]])
    paths.append(p)

    p = out / "runs.csv"
    with p.open("w", newline="") as f:
        w = _SafeWriter(f)
        w.writerow(["run_id", "subject", "kind", "condition", "trajectory", "step", "attempt",
                    "status", "rmse", "n_samples", "started_at", "ended_at", "reason",
                    *st.RUN_QUALITY])
        for r in runs:
            w.writerow([r["id"], r["subject_code"], r["kind"], r["condition"], r["trajectory"],
                        r["step"], r["attempt"], r["status"], r["rmse"], r["n_samples"],
                        r["started_at"], r["ended_at"], r["reason"],
                        *[r[k] for k in st.RUN_QUALITY]])
    paths.append(p)

    p = out / "questionnaires.csv"
    qs = st.list_questionnaires(store=store, study_id=sid)
    item_ids = sorted({k for q in qs for k in json.loads(q["answers_json"])})
    with p.open("w", newline="") as f:
        w = _SafeWriter(f)
        w.writerow(["subject", "condition", *item_ids, "notes", "submitted_at"])
        for q in qs:
            a = json.loads(q["answers_json"])
            w.writerow([q["subject_code"], q["condition"], *[a.get(i) for i in item_ids],
                        q["notes"], q["submitted_at"]])
    paths.append(p)

    p = out / "samples.csv"
    cols = st.SAMPLE_COLUMNS
    with p.open("w", newline="") as f:
        # The sample values are numbers (written as text by %.9g, so a negative one starts
        # with "-"): only the text columns go through safe_cell.
        w = csv.writer(f)
        w.writerow(["run_id", "subject", "condition", "trajectory", "attempt", "status", *cols])
        for r in runs:
            samples = st.get_samples(store=store, run_id=r["id"])
            pre = [r["id"], *map(safe_cell, (r["subject_code"], r["condition"] or "",
                                             r["trajectory"])),
                   r["attempt"], r["status"]]
            for row in samples:
                w.writerow([*pre, int(row[0]), *(f"{v:.9g}" for v in row[1:])])
    paths.append(p)

    p = out / "results.csv"
    with p.open("w", newline="") as f:
        w = _SafeWriter(f)
        w.writerow(["key", "value"])
        try:
            flat = []
            _flatten("", analyze(store=store, study_id=sid).to_dict(), flat)
            w.writerows(flat)
        except ValueError as exc:
            w.writerow(["error", str(exc)])
    paths.append(p)
    p = out / "README.md"
    p.write_text(README)
    paths.append(p)
    return paths
