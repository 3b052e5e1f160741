"""``lisc export``: a bundle someone redoes the analysis from (unblinded: experimenter side).

One folder: README.md, codebook.csv, subjects.csv, runs.csv, questionnaires.csv (long),
samples.csv, events.csv, results.csv, the study config (study.toml as entered, and
study.json as stored), the controller design (design.json) and manifest.sha256 over all of
them. Tables are written with pandas; timestamps are ISO 8601 UTC; no cell holds JSON.
"""
from __future__ import annotations

import datetime
import hashlib
import json
from pathlib import Path


from study import storage as st
from study.analysis.analyze import analyze
from study.protocol.enrolment import participant_hash
from study.protocol.steps import steps
from study.analysis.tables import iso_utc, run_condition, runs_frame

__all__ = ["export_csv", "EXPORT_FILES", "BUNDLE_FILES", "ExportTargetError", "safe_cell", "CODEBOOK"]

EXPORT_FILES = ("README.md", "codebook.csv", "subjects.csv", "runs.csv", "questionnaires.csv",
                "samples.csv", "events.csv", "results.csv", "study.json", "design.json",
                "manifest.sha256")
#: every name the bundle may write (study.toml when the study was made from one)
BUNDLE_FILES = (*EXPORT_FILES, "study.toml")


#: A text cell starting with one of these is read as a formula by spreadsheet programs.
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def safe_cell(v):
    """OWASP's rule against CSV formula injection: a text cell that starts with ``=``,
    ``+``, ``-``, ``@``, a tab or a carriage return gets a leading ``'``; numbers (and
    None) are left as they are."""
    if isinstance(v, str) and v.startswith(FORMULA_START):
        return "'" + v
    return v


_COND = "NC, FISC, LISC"
#: Every fixed column of every table: (type, unit, meaning, allowed values). Columns made
#: per condition or per audit detail are described by the patterns in :func:`_codebook`.
CODEBOOK = {
    "subjects.csv": {
        "subject": ("text", "", "the subject's code, as the experimenter entered it", ""),
        "idx": ("integer", "", "enrolment index (0 = first)", "≥ 0"),
        "sequence_index": ("integer", "", "the Williams sequence given (idx mod 6)", "0–5"),
        "age": ("integer", "years", "age as entered", "1–129 or empty"),
        "gender": ("text", "", "as entered", ""),
        "step": ("integer", "", "the protocol step the subject is at (0 = consent)", "≥ 0"),
        "at_step": ("text", "", "that step's kind", "consent, instructions, familiarisation, "
                    "run, questionnaire, final, done"),
        "virtual": ("boolean", "", "a virtual subject of `lisc pilot`, not a person",
                    "True, False"),
        "final_notes": ("text", "", "the subject's last free-text notes", ""),
        "created_at": ("timestamp", "ISO 8601 UTC", "enrolment time", ""),
        "participant_hash": ("text", "", "an online subject's platform id as a keyed hash "
                             "(HMAC-SHA256 with the study's own key, 16 hex digits: the "
                             "same id gives the same hash within the study; the id itself "
                             "is not exported)", "16 hex digits or empty"),
        "participant_id": ("text", "", "the online subject's platform id itself (only in a "
                           "bundle written with --with-ids: personal data)", ""),
        "join_params": ("text", "", "the other query parameters the online subject came "
                        "with (JSON)", ""),
        "completion_code": ("text", "", "the online subject's completion code (shown on "
                            "their last page)", "8 characters or empty"),
    },
    "runs.csv": {
        "run_id": ("integer", "", "the run attempt's id (samples.csv refers to it)", "≥ 1"),
        "subject": ("text", "", "subject code", ""),
        "kind": ("text", "", "practice or trial run", "familiarisation, trial"),
        "condition": ("text", "", "the run's condition (the familiarisation: practice)",
                      _COND + ", practice"),
        "controller": ("text", "", "the controller that ran (the familiarisation: NC, free "
                       "practice)", _COND),
        "label": ("text", "", "the neutral label the subject saw", "Practice, Controller A/B/C"),
        "period": ("integer", "", "the condition's position in the subject's order "
                   "(0 = familiarisation)", "0–3"),
        "position": ("integer", "", "the run's position within its condition", "1, 2"),
        "trajectory": ("text", "", "the reference course", "step, v"),
        "step": ("integer", "", "the protocol step of the run", "≥ 0"),
        "attempt": ("integer", "", "attempt number of this step (repeats after interruptions)",
                    "≥ 1"),
        "status": ("text", "", "how the attempt ended", "running, complete, interrupted, "
                   "restarted, aborted, invalid"),
        "counted": ("boolean", "", "enters the analysis: the latest complete trial attempt "
                    "of its subject, condition and trajectory", "True, False"),
        "reason": ("text", "", "why an attempt did not complete", ""),
        "n_samples": ("integer", "ticks", "samples recorded (25 per second)", "≥ 0"),
        "stale_fraction": ("number", "", "share of samples whose input was stale "
                           "(older than 0.2 s, recorded as zero)", "0–1"),
        "rmse": ("number", "m", "RMSE of d_m over the run", "≥ 0"),
        "started_at": ("timestamp", "ISO 8601 UTC", "start of the attempt", ""),
        "ended_at": ("timestamp", "ISO 8601 UTC", "end of the attempt", ""),
        "stale_samples": ("integer", "ticks", "samples with stale input", "≥ 0"),
        "paused_s": ("number", "s", "time the run spent paused", "≥ 0"),
        "missed_ticks": ("integer", "ticks", "ticks later than one period", "≥ 0"),
        "dropped_inputs": ("integer", "", "out-of-order input messages dropped", "≥ 0"),
    },
    "questionnaires.csv": {
        "subject": ("text", "", "subject code", ""),
        "condition": ("text", "", "the condition rated", _COND),
        "label": ("text", "", "the neutral label the subject saw", "Controller A/B/C"),
        "item": ("text", "", "questionnaire item id (study.json: items)", ""),
        "answer": ("integer", "points", "the answer on the item's scale", "min–max of the item"),
        "notes": ("text", "", "the subject's notes on this condition", ""),
        "submitted_at": ("timestamp", "ISO 8601 UTC", "submission time", ""),
    },
    "samples.csv": {
        "run_id": ("integer", "", "runs.csv run_id", "≥ 1"),
        "subject": ("text", "", "subject code", ""),
        "kind": ("text", "", "runs.csv kind", "familiarisation, trial"),
        "condition": ("text", "", "runs.csv condition", _COND + ", practice"),
        "controller": ("text", "", "the controller that ran", _COND),
        "trajectory": ("text", "", "the reference course", "step, v"),
        "attempt": ("integer", "", "runs.csv attempt", "≥ 1"),
        "status": ("text", "", "runs.csv status", ""),
        "k": ("integer", "ticks", "sample index (t = k·0.04 s)", "≥ 0"),
        "t": ("number", "s", "time in the run", "≥ 0"),
        "s": ("number", "m", "path coordinate along the course", "≥ 0"),
        "d_m": ("number", "m", "the tip's lateral error to the red line (outward positive)", ""),
        "d_alpha": ("number", "rad", "the manipulator's orientation error", ""),
        "d_v": ("number", "m", "the vehicle's lateral error (left positive)", ""),
        "d_theta": ("number", "rad", "the vehicle's orientation error", ""),
        "r_m": ("number", "m", "the red line's offset from its nominal reach", ""),
        "kappa": ("number", "1/m", "road curvature", ""),
        "u_a": ("number", "rad", "the automation's steering angle", ""),
        "uh_a": ("number", "m/s", "the human's arm extension rate", ""),
        "uh_alpha": ("number", "rad/s", "the human's arm swing rate", ""),
        "axis_0": ("number", "", "input axis in/out as held", "−1–1"),
        "axis_1": ("number", "", "input axis forward/back as held", "−1–1"),
        "stale": ("number", "", "the input was stale this tick", "0, 1"),
        "paused": ("number", "", "the first tick after a pause", "0, 1"),
        "lateness": ("number", "s", "the tick's start after its deadline", "≥ 0"),
        "view": ("number", "", "the subject's view this tick (empty: before schema v3)",
                 "0 top-down, 1 chase"),
    },
    "events.csv": {
        "event_id": ("integer", "", "audit log id (in order)", "≥ 1"),
        "at": ("timestamp", "ISO 8601 UTC", "when it happened", ""),
        "kind": ("text", "", "what happened (consent, run_paused, run_resumed, "
                 "experimenter_pause, run_restart, run_crashed, view_changed, …)", ""),
        "subject": ("text", "", "subject code, if any", ""),
        "run_id": ("integer", "", "runs.csv run_id, if any", ""),
    },
    "results.csv": {
        "key": ("text", "", "a path into `lisc analyze --json`", ""),
        "value": ("text or number", "", "its value", ""),
    },
}


def _write(df, path: Path, whole=frozenset()) -> Path:
    """A table as CSV: every text cell through :func:`safe_cell` whatever its dtype (pandas 3
    gives text columns the ``str`` dtype, not ``object``), numbers as numbers, and ids and
    counts with gaps (an event without a run) as whole numbers, not 1.0: the columns of
    :data:`_INT_COLUMNS` and those named in ``whole`` (audit details recorded as integers)."""
    import pandas as pd
    df = df.copy()
    for c in df.columns:
        col = df[c]
        if (c in _INT_COLUMNS or c in whole) and (
                pd.api.types.is_float_dtype(col) or col.dtype == object) and _all_whole(col):
            df[c] = col.astype("Int64")
        elif col.dtype == object or pd.api.types.is_string_dtype(col):
            df[c] = col.map(safe_cell)
    df.to_csv(path, index=False, **CSV_FORMAT)
    return path


#: RFC 4180's line ends. The csv writer quotes a field holding any character of the line
#: terminator; with pandas' default "\n" a bare CR in a note went out unquoted, and readers
#: split the row there (66 rows of questionnaires.csv read back instead of 63).
CSV_FORMAT = {"lineterminator": "\r\n"}


def _all_whole(col) -> bool:
    """Whether every value present is a whole number (no text, no fraction, no bool)."""
    try:
        return all(not isinstance(v, (bool, str)) and float(v).is_integer()
                   for v in col.dropna())
    except (TypeError, ValueError):
        return False


#: Columns that hold ids or counts (pandas makes them floats where one is missing).
_INT_COLUMNS = {"run_id", "event_id", "age", "n_samples", "stale_samples", "missed_ticks",
                "dropped_inputs", "attempt", "step", "idx", "sequence_index", "period",
                "position"}


def _codebook(tables: dict) -> list:
    rows = []
    for name, df in tables.items():
        fixed = CODEBOOK[name]
        for col in df.columns:
            if col in fixed:
                typ, unit, meaning, allowed = fixed[col]
            elif col.startswith("order_"):
                typ, unit, meaning, allowed = ("text", "", f"the condition in period "
                                               f"{col[6:]} of the subject's order", _COND)
            elif col.startswith("label_"):
                typ, unit, meaning, allowed = ("text", "", f"the neutral label of {col[6:]} "
                                               "for this subject", "Controller A/B/C")
            elif col.startswith("trajectory_"):
                cond, pos = col[len("trajectory_"):].rsplit("_", 1)
                typ, unit, meaning, allowed = ("text", "", f"the course of {cond}'s run "
                                               f"{pos}", "step, v")
            elif col.startswith("detail_"):
                typ, unit, meaning, allowed = ("text or number", "", f"the event's "
                                               f"'{col[7:]}' detail", "")
            else:
                raise KeyError(f"{name}: column {col!r} has no codebook entry")
            rows.append({"table": name, "column": col, "type": typ, "unit": unit,
                         "meaning": meaning, "allowed_values": allowed})
    return rows


README = """# lisc export: study #{sid} {name!r}

Written by `lisc export` (lisc {version}) on {when} from `{db}`. Unblinded: it maps the
neutral labels to the conditions; keep it on the experimenter's side.

{privacy}

| file | what it holds |
|---|---|
| codebook.csv | every column of every table: type, unit, meaning, allowed values |
| subjects.csv | one row per enrolled subject: the condition order, the labels, the course order |
| runs.csv | one row per run attempt: condition and label, period and position, status and reason, samples, stale fraction, RMSE; `counted` marks the attempts the analysis uses |
| questionnaires.csv | one row per answer (subject, condition, label, item, answer) |
| samples.csv | every tick of every attempt (25 per second) |
| events.csv | the audit log: consent, pauses with their reasons, restarts, aborts, errors, view switches |
| results.csv | the analysis (`lisc analyze --json`) as key, value rows |
| study.toml, study.json | the study config as entered (TOML, if it was given as a file) and as stored |
| design.json | the controller gains and the model parameters the study ran |
| manifest.sha256 | SHA-256 of every file above (`sha256sum -c manifest.sha256`) |

The analysis in results.csv can be redone from runs.csv alone: per subject and condition the
mean RMSE of the `counted` trial runs (one per trajectory); H1 a one-tailed paired t-test of
LISC against NC, H2 a paired TOST of FISC − LISC within the bounds in study.json.

Timestamps are ISO 8601 in UTC. Text cells: a text cell that begins with =, +, -, @, a tab or
a carriage return is written with a leading ' (apostrophe), so that a spreadsheet shows it as
text instead of running it as a formula (OWASP, CSV injection). Remove that one leading ' to
get the text as entered. Numbers are written as numbers.
"""


def _flatten(prefix, o, out):
    if isinstance(o, dict):
        for k, v in o.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(o, (list, tuple)):
        for i, v in enumerate(o):
            _flatten(f"{prefix}[{i}]", v, out)
    else:
        out.append((prefix, o))


class ExportTargetError(ValueError):
    """The folder given for the bundle cannot take it as it is."""


def _prepare_folder(out: Path, *, force: bool) -> None:
    """An empty folder for the bundle, or (``force``) one whose files of the bundle's names
    are removed first: a file is never written through a symlink someone left there (a
    ``runs.csv`` linking to ``~/.bashrc`` would have been overwritten)."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ExportTargetError(f"{out} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    present = sorted(p.name for p in out.iterdir())
    if present and not force:
        raise ExportTargetError(
            f"folder {out} is not empty ({len(present)} entries, e.g. {present[0]!r}); "
            "give an empty or new folder, or --force to write the bundle into it")
    for name in BUNDLE_FILES:
        p = out / name
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.exists():
            raise ExportTargetError(f"{p} is in the way (not a file)")


def export_csv(*, store: st.Store, out_dir, study_id: int | None = None,
               force: bool = False, with_ids: bool = False, redact: bool = False) -> list:
    """Write the bundle into ``out_dir`` (a new or empty folder; with ``force`` an existing
    one, whose files named as the bundle's are replaced, never written through a link);
    return the paths of its files.

    An online subject's platform id is personal data: the bundle holds its keyed hash, and
    the id itself only ``with_ids``. ``redact`` leaves out the subjects' free-text notes
    too. The bundle's README says which was chosen."""
    import pandas as pd
    from importlib.metadata import PackageNotFoundError, version
    studies = st.list_studies(store=store)
    if not studies:
        raise ValueError("the database holds no study")
    sid = study_id if study_id is not None else studies[-1].id
    study = st.get_study(store=store, study_id=sid)
    cfg = study.config
    out = Path(out_dir)
    _prepare_folder(out, force=force)
    subjects = st.list_subjects(store=store, study_id=sid)
    by_id = {s.id: s for s in subjects}
    runs = st.list_runs(store=store, study_id=sid)
    events = [e for e in st.list_events(store=store)
              if e.study_id == sid or e.subject_id in by_id]
    virtual = {e.subject_id for e in events if e.kind == "virtual_subject"}
    tables = {}

    key = st.id_key(store=store, study_id=sid)
    rows = []
    for s in subjects:
        order = s.order
        labels = s.labels
        trajs = s.trajectories
        row = {"subject": s.code, "idx": s.idx, "sequence_index": s.sequence_index}
        row.update({f"order_{i + 1}": c for i, c in enumerate(order)})
        row.update({f"label_{c}": labels.get(c) for c in cfg["conditions"]})
        for c in cfg["conditions"]:
            row.update({f"trajectory_{c}_{i + 1}": t for i, t in enumerate(trajs.get(c, []))})
        row.update({"age": s.age, "gender": s.gender, "step": s.step,
                    "at_step": steps(s)[s.step].kind, "virtual": s.id in virtual,
                    "final_notes": None if redact else s.final_notes,
                    "created_at": iso_utc(s.created_at),
                    "participant_hash": participant_hash(key, s.participant_id),
                    "join_params": json.dumps(s.join_params) if s.join_params else None,
                    "completion_code": s.completion_code})
        if with_ids:
            row["participant_id"] = s.participant_id
        rows.append(row)
    tables["subjects.csv"] = pd.DataFrame(rows, columns=list(rows[0]) if rows else
                                          list(CODEBOOK["subjects.csv"]))

    tables["runs.csv"] = runs_frame(store=store, study_id=sid)

    rows = []
    for q in st.list_questionnaires(store=store, study_id=sid):
        labels = by_id[q.subject_id].labels
        for item, ans in q.answers.items():
            rows.append({"subject": q.subject_code, "condition": q.condition,
                         "label": labels.get(q.condition), "item": item, "answer": ans,
                         "notes": "" if redact else q.notes,
                         "submitted_at": iso_utc(q.submitted_at)})
    tables["questionnaires.csv"] = pd.DataFrame(rows, columns=list(CODEBOOK["questionnaires.csv"]))

    rows = []
    for e in events:
        row = {"event_id": e.id, "at": iso_utc(e.at), "kind": e.kind,
               "subject": by_id[e.subject_id].code if e.subject_id in by_id else None,
               "run_id": e.run_id}
        for k, v in sorted(e.detail.items()):
            row[f"detail_{k}"] = v if isinstance(v, (int, float, str, bool)) or v is None \
                else "; ".join(map(str, v)) if isinstance(v, list) else str(v)
        rows.append(row)
    ev = pd.DataFrame(rows)
    # a detail recorded as a whole number every time stays one (not 1.0)
    whole_details = frozenset(
        c for c in ev.columns if c.startswith("detail_") and
        (vals := [r[c] for r in rows if r.get(c) is not None]) and
        all(isinstance(v, int) and not isinstance(v, bool) for v in vals))
    if ev.empty:
        ev = pd.DataFrame(columns=list(CODEBOOK["events.csv"]))
    fixed = list(CODEBOOK["events.csv"])
    tables["events.csv"] = ev[fixed + sorted(c for c in ev.columns if c not in fixed)]

    paths = []
    for name in ("subjects.csv", "runs.csv", "questionnaires.csv", "events.csv"):
        paths.append(_write(tables[name], out / name,
                            whole_details if name == "events.csv" else frozenset()))

    # samples: one run at a time (a study can hold millions of rows)
    cols = list(st.SAMPLE_COLUMNS)
    p = out / "samples.csv"
    head = ["run_id", "subject", "kind", "condition", "controller", "trajectory", "attempt",
            "status", *cols]
    pd.DataFrame(columns=head).to_csv(p, index=False, **CSV_FORMAT)
    for r in runs:
        df = st.samples_frame(store=store, run_id=r.id)
        if df.empty:
            continue
        cond, ctrl = run_condition(r)
        for c, v in (("status", r.status), ("attempt", r.attempt),
                     ("trajectory", r.trajectory), ("controller", ctrl), ("condition", cond),
                     ("kind", r.kind), ("subject", safe_cell(r.subject_code)),
                     ("run_id", r.id)):
            df.insert(0, c, v)
        df[head].to_csv(p, mode="a", header=False, index=False, float_format="%.9g",
                        **CSV_FORMAT)
    tables["samples.csv"] = pd.DataFrame(columns=head)
    paths.append(p)

    flat = []
    try:
        _flatten("", analyze(store=store, study_id=sid).to_dict(), flat)
    except ValueError as exc:
        flat = [("error", str(exc))]
    tables["results.csv"] = pd.DataFrame(flat, columns=["key", "value"])
    paths.append(_write(tables["results.csv"], out / "results.csv"))

    paths.append(_write(pd.DataFrame(_codebook(tables)), out / "codebook.csv"))
    p = out / "study.json"
    p.write_text(json.dumps(cfg, indent=1, ensure_ascii=False))
    paths.append(p)
    if study.config_toml:
        p = out / "study.toml"
        p.write_text(study.config_toml)
        paths.append(p)
    p = out / "design.json"
    p.write_text(json.dumps({"controllers": study.controllers,
                             "params": study.params}, indent=1))
    paths.append(p)
    try:
        ver = version("lisc")
    except PackageNotFoundError:
        ver = "not installed"
    p = out / "README.md"
    privacy = ("**This bundle holds the online participants' platform ids** "
               "(`subjects.csv: participant_id`, written with `--with-ids`): personal data; "
               "share it as such." if with_ids else
               "Online participants' platform ids are not in this bundle: `participant_hash` "
               "is a keyed hash of each (the key stays in the study's database), the same for "
               "the same id. `lisc export --with-ids` adds the ids.")
    if redact:
        privacy += (" The subjects' free-text notes were left out (`--redact`): "
                    "`final_notes` and `notes` are empty.")
    p.write_text(README.format(sid=sid, name=study.name, version=ver, db=store.where,
                               when=iso_utc(datetime.datetime.now().timestamp()),
                               privacy=privacy))
    paths.append(p)
    p = out / "manifest.sha256"
    lines = []
    for q in paths:
        with open(q, "rb") as f:   # in chunks: samples.csv can be gigabytes
            h = hashlib.file_digest(f, "sha256").hexdigest()
        lines.append(f"{h}  {Path(q).name}")
    p.write_text("\n".join(lines) + "\n")
    paths.append(p)
    return paths
