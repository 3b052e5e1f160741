"""The study configuration (TOML). ``lisc study init FILE`` writes :data:`DEFAULT_TOML`."""
from __future__ import annotations

import dataclasses
import math
import re

from controllers.references import TRAJECTORY_TYPES
from controllers.runtime import CONDITIONS

__all__ = ["StudyConfig", "QuestionItem", "SubjectTexts", "TestFamily", "ConfigError",
           "load_config", "parse_config", "subject_texts", "families_of", "DEFAULT_TOML",
           "VIEW_MODES", "DEFAULT_BOUNDS_JUSTIFICATION"]

#: Who decides the subject's view: fixed top-down, fixed chase, or the subject (a switch
#: on the page; every switch is in the audit log and in each sample's ``view``).
VIEW_MODES = ("top", "chase", "subject-choice")

#: Words that would unblind a subject (the condition codes and their long names); no text
#: a subject reads may contain them.
_UNBLINDING = re.compile(r"(?<![A-Za-z0-9_])(NC|FISC|LISC|FI|LI)(?![A-Za-z0-9_])|"
                         r"non-cooperative|full information|limited information", re.I)


class ConfigError(ValueError):
    """The study config is malformed; the message names the field."""


@dataclasses.dataclass(frozen=True)
class QuestionItem:
    id: str
    text: str
    low: str
    high: str
    min: int = 0
    max: int = 10


PAPER_ITEMS = (
    QuestionItem("Q1", "How do you assess your task performance?", "insufficient", "very good"),
    QuestionItem("Q2", "How intuitive did you find the support?", "not intuitive",
                 "very intuitive"),
    QuestionItem("Q3", "How useful was the support to better accomplish the task?",
                 "very disturbing", "very helpful"),
)


@dataclasses.dataclass(frozen=True)
class TestFamily:
    """Tests whose error rate is controlled together: ``alpha`` family-wise, by
    ``correction`` ("bonferroni", "holm" or "none") over ``m`` tests (default: the
    family's own; more when its α also covers tests outside it)."""

    name: str
    hypothesis: str          # "H1" (LISC better than NC) or "H2" (FISC ≡ LISC)
    outcomes: tuple          # "rmse" and questionnaire item ids
    alpha: float
    correction: str = "bonferroni"
    m: int | None = None


#: Why the default equivalence bounds are what they are (the report and the
#: preregistration print it; a config that sets its own bounds must give its own).
DEFAULT_BOUNDS_JUSTIFICATION = (
    "lisc's defaults. RMSE ±0.1 m: about a third of the paper's FISC and LISC RMSE "
    "(0.327 and 0.349 m), well inside the tip's working width; a smaller difference would "
    "not change which support a driver could use. Questionnaire ±1 point on the 0–10 "
    "scales: one scale step, the resolution of the answers.")


@dataclasses.dataclass(frozen=True)
class SubjectTexts:
    """The texts of the subject's pages (plain text; a blank line starts a paragraph).
    None: a default written from the study's own numbers (:func:`subject_texts`)."""

    consent: str | None = None
    instructions: str | None = None
    questionnaire: str | None = None     # above the questionnaire's items
    done: str | None = None              # the last page


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    name: str = "LISC study"
    seed: int = 1
    conditions: tuple = CONDITIONS
    controllers: str = "published"          # "published" or a design JSON path
    v: float | None = None                  # None: the design's own velocity
    trajectories: tuple = TRAJECTORY_TYPES
    familiarisation_s: float = 250.0
    run_s: float = 100.0
    items: tuple = PAPER_ITEMS
    alpha_h1: float = 0.02
    bonferroni: int = 2
    alpha_h2: float = 0.05
    tost_rmse: tuple = (-0.1, 0.1)          # m, FISC − LISC
    tost_items: tuple = (-1.0, 1.0)         # points, FISC − LISC
    bounds_justification: str = DEFAULT_BOUNDS_JUSTIFICATION
    families: tuple | None = None           # None: families_of() builds the paper's
    input_timeout_s: float = 0.5            # no input message for this long pauses the run
    max_stale_fraction: float = 0.02        # a trial run with more stale samples is invalid
    view: str = "top"                       # one of VIEW_MODES
    texts: SubjectTexts = SubjectTexts()

    @property
    def alpha_h1_corrected(self) -> float:
        return self.alpha_h1 / self.bonferroni

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["items"] = [dataclasses.asdict(i) for i in self.items]
        d["texts"] = {k: v for k, v in dataclasses.asdict(self.texts).items() if v is not None}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "StudyConfig":
        """The inverse of :meth:`to_dict` (a stored study's config; keys a later lisc added
        take their defaults)."""
        d = dict(d)
        d["items"] = tuple(QuestionItem(**i) for i in d["items"])
        d["texts"] = SubjectTexts(**d.get("texts", {}))
        if d.get("families") is not None:
            d["families"] = tuple(TestFamily(**{**f, "outcomes": tuple(f["outcomes"])})
                                  for f in d["families"])
        for k in ("conditions", "trajectories", "tost_rmse", "tost_items"):
            d[k] = tuple(d[k])
        return cls(**d)


def _about(seconds: float) -> str:
    s = float(seconds)
    if s < 120:
        return f"{round(s)} seconds"
    return f"{round(s / 60)} minutes"


def subject_texts(cfg: StudyConfig) -> dict:
    """The texts the subject's pages show: the config's own, else defaults that state this
    study's numbers (conditions, courses, durations, questions)."""
    n_c, n_t, n_q = len(cfg.conditions), len(cfg.trajectories), len(cfg.items)
    courses = "one course" if n_t == 1 else f"{n_t} courses"
    questions = "one short question" if n_q == 1 else f"{n_q} short questions"
    view = {"top": "The view shows the tractor from above.",
            "chase": "The view shows the tractor from behind.",
            "subject-choice": "The view shows the tractor from above; the switch under the "
                              "view shows it from behind instead."}[cfg.view]
    t = cfg.texts
    return {
        "consent": t.consent or (
            "In this study you steer the arm of a tractor on a screen while the tractor "
            "drives itself. Your task is to keep the blue tip of the arm on the red line as "
            f"well as you can.\n\nAfter {_about(cfg.familiarisation_s)} of practice you "
            f"will try {n_c} support settings, each on {courses} of about "
            f"{_about(cfg.run_s)}, and answer {questions} after each setting. Your data "
            "are stored under a code, not your name. You can stop at any time."),
        "instructions": t.instructions or (
            "Keyboard: hold ←/→ (or A/D) to pull the arm in or push it out, and ↑/↓ (or "
            "W/S) to swing it forward or back. Gamepad: use the left stick.\n\n"
            f"{view} Each drive starts after a countdown. If the connection drops, the "
            "drive pauses and continues by itself after a new countdown."),
        "questionnaire": t.questionnaire or "Please rate the support you just drove with.",
        "done": t.done or "You have finished. Please tell the experimenter.",
    }


DEFAULT_TOML = '''# lisc study configuration. Every field is optional; these are the defaults.
# Written by `lisc study init`. Durations in seconds, RMSE bounds in metres.

name = "LISC study"
# Seed of everything drawn per subject: the order of the two trajectories inside a
# condition and the neutral labels. The condition order is the Williams design (6
# sequences for 3 conditions): subject i gets sequence i mod 6.
seed = 1

# Condition codes (experimenter side only; subjects see "Controller A/B/C").
conditions = ["NC", "FISC", "LISC"]
# "published": the paper's printed gains; or the path of a design JSON from `lisc design`.
controllers = "published"
# Vehicle velocity in m/s. Leave unset to use the design's own velocity; a design file must
# have been computed for the same v (`lisc design --v`).
# v = 1.2

trajectories = ["step", "v"]
familiarisation_s = 250.0   # free practice before the first condition
run_s = 100.0               # one run; each condition has one run per trajectory type
# Data quality. The subject's page sends its input 30 times a second: a run pauses when no
# input has arrived for input_timeout_s (a frozen page, a sleeping laptop, a stalled
# network) and resumes after the countdown. A trial run in which more than
# max_stale_fraction of the samples had stale input (older than 0.2 s, recorded as zero) is
# marked invalid and repeated; the analysis uses valid runs only.
input_timeout_s = 0.5
max_stale_fraction = 0.02

# The subject's view: "top" (from above), "chase" (from behind the tractor) or
# "subject-choice" (a switch on the page; every switch is recorded).
view = "top"

[hypotheses]
# H1: LISC better than NC, one-tailed paired t-test, alpha Bonferroni-corrected.
alpha_h1 = 0.02
bonferroni = 2              # H1's alpha is divided by this (0.02 / 2 = 0.01)
# H2: FISC and LISC equivalent, paired TOST with the bounds below (90 % CI).
alpha_h2 = 0.05
tost_rmse = [-0.1, 0.1]     # equivalence bounds for RMSE (m), on FISC − LISC
tost_items = [-1.0, 1.0]    # equivalence bounds for Q1-Q3 (points), on FISC − LISC
# Why differences inside the bounds do not matter: required when you change the bounds
# (the report and `lisc plan --prereg` print it).
# bounds_justification = "..."
# The test families (default: the paper's, as below). Each family controls its error rate
# together: alpha family-wise, correction "bonferroni", "holm" or "none", over m tests
# (default: the family's own number).
# [[hypotheses.families]]
# name = "H1 on RMSE"
# hypothesis = "H1"
# outcomes = ["rmse"]
# alpha = 0.02
# correction = "bonferroni"
# m = 2
# [[hypotheses.families]]
# name = "H1 on the questionnaire"
# hypothesis = "H1"
# outcomes = ["Q1", "Q2", "Q3"]
# alpha = 0.01
# correction = "holm"
# [[hypotheses.families]]
# name = "H2 on each outcome"
# hypothesis = "H2"
# outcomes = ["rmse", "Q1", "Q2", "Q3"]
# alpha = 0.05
# correction = "none"

# The questionnaire after each condition: 0..10 scales with the paper's anchors.
[[items]]
id = "Q1"
text = "How do you assess your task performance?"
low = "insufficient"
high = "very good"

[[items]]
id = "Q2"
text = "How intuitive did you find the support?"
low = "not intuitive"
high = "very intuitive"

[[items]]
id = "Q3"
text = "How useful was the support to better accomplish the task?"
low = "very disturbing"
high = "very helpful"

# The texts of the subject's pages (plain text, a blank line starts a paragraph). Unset:
# defaults that state this study's numbers. No text may name a condition.
# [texts]
# consent = "..."
# instructions = "..."
# questionnaire = "..."
# done = "..."
'''


def _num(d, key, default, *, positive=False, prob=False):
    val = d.get(key, default)
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise ConfigError(f"{key}: expected a number, got {val!r}")
    if positive and val <= 0:
        raise ConfigError(f"{key}: expected > 0, got {val}")
    if prob and not (0 < val < 1):
        raise ConfigError(f"{key}: expected 0 < {key} < 1, got {val}")
    return float(val)


def _bounds(d, key, default):
    val = d.get(key, list(default))
    if (not isinstance(val, (list, tuple)) or len(val) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in val)):
        raise ConfigError(f"{key}: expected [low, high], got {val!r}")
    lo, hi = float(val[0]), float(val[1])
    if not lo < 0 < hi:
        raise ConfigError(f"{key}: expected low < 0 < high, got [{lo}, {hi}]")
    return (lo, hi)


def parse_config(data: dict) -> StudyConfig:
    """A :class:`StudyConfig` from a parsed TOML document."""
    base = StudyConfig()
    known = {"name", "seed", "conditions", "controllers", "v", "trajectories",
             "familiarisation_s", "run_s", "hypotheses", "items", "input_timeout_s",
             "max_stale_fraction", "view", "texts"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"unknown field(s) {sorted(unknown)}")
    name = data.get("name", base.name)
    if not isinstance(name, str) or not name.strip():
        raise ConfigError("name: expected a non-empty string")
    seed = data.get("seed", base.seed)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"seed: expected an integer, got {seed!r}")
    conds = tuple(data.get("conditions", base.conditions))
    if sorted(conds) != sorted(CONDITIONS):
        raise ConfigError(f"conditions: expected the three codes {list(CONDITIONS)}, got {list(conds)}")
    trajs = tuple(data.get("trajectories", base.trajectories))
    if not trajs or any(t not in TRAJECTORY_TYPES for t in trajs) or len(set(trajs)) != len(trajs):
        raise ConfigError(f"trajectories: expected a subset of {list(TRAJECTORY_TYPES)}, got {list(trajs)}")
    ctrl = data.get("controllers", base.controllers)
    if not isinstance(ctrl, str) or not ctrl:
        raise ConfigError("controllers: expected 'published' or a design JSON path")
    v = data.get("v", None)
    if v is not None:
        v = _num(data, "v", None, positive=True)
    h = data.get("hypotheses", {})
    if not isinstance(h, dict):
        raise ConfigError("hypotheses: expected a table")
    unknown_h = set(h) - {"alpha_h1", "bonferroni", "alpha_h2", "tost_rmse", "tost_items",
                          "bounds_justification", "families"}
    if unknown_h:
        raise ConfigError(f"hypotheses: unknown field(s) {sorted(unknown_h)}")
    bonf = h.get("bonferroni", base.bonferroni)
    if isinstance(bonf, bool) or not isinstance(bonf, int) or bonf < 1:
        raise ConfigError(f"hypotheses.bonferroni: expected an integer ≥ 1, got {bonf!r}")
    items_raw = data.get("items", None)
    if items_raw is None:
        items = base.items
    else:
        if not isinstance(items_raw, list) or not items_raw:
            raise ConfigError("items: expected a list of questionnaire items")
        items = []
        for i, it in enumerate(items_raw):
            if not isinstance(it, dict):
                raise ConfigError(f"items[{i}]: expected a table")
            for f in ("id", "text", "low", "high"):
                if not isinstance(it.get(f), str) or not it[f].strip():
                    raise ConfigError(f"items[{i}].{f}: expected a non-empty string")
                _subject_text(f"items[{i}].{f}", it[f])
            lo, hi = it.get("min", 0), it.get("max", 10)
            if not (isinstance(lo, int) and isinstance(hi, int) and lo < hi):
                raise ConfigError(f"items[{i}]: expected integer min < max")
            items.append(QuestionItem(it["id"], it["text"], it["low"], it["high"], lo, hi))
        if len({i.id for i in items}) != len(items):
            raise ConfigError("items: ids must be unique")
        items = tuple(items)
    return StudyConfig(
        name=name.strip(), seed=seed, conditions=conds, controllers=ctrl, v=v,
        trajectories=trajs, familiarisation_s=_num(data, "familiarisation_s",
                                                   base.familiarisation_s, positive=True),
        run_s=_num(data, "run_s", base.run_s, positive=True), items=items,
        alpha_h1=_num(h, "alpha_h1", base.alpha_h1, prob=True), bonferroni=bonf,
        alpha_h2=_num(h, "alpha_h2", base.alpha_h2, prob=True),
        tost_rmse=_bounds(h, "tost_rmse", base.tost_rmse),
        tost_items=_bounds(h, "tost_items", base.tost_items),
        bounds_justification=_justification(h),
        families=_families(h, items),
        input_timeout_s=_input_timeout(data, base.input_timeout_s),
        max_stale_fraction=_stale_fraction(data, base.max_stale_fraction),
        view=_view(data, base.view), texts=_texts(data))


def _justification(h) -> str:
    if "bounds_justification" not in h:
        base = StudyConfig()
        if (_bounds(h, "tost_rmse", base.tost_rmse) != base.tost_rmse
                or _bounds(h, "tost_items", base.tost_items) != base.tost_items):
            raise ConfigError("hypotheses.bounds_justification: required with your own "
                              "tost_rmse/tost_items: say why a difference inside the bounds "
                              "does not matter (the report and the preregistration print it)")
        return DEFAULT_BOUNDS_JUSTIFICATION
    val = h["bounds_justification"]
    if not isinstance(val, str) or len(val.strip()) < 20:
        raise ConfigError("hypotheses.bounds_justification: expected a sentence or more "
                          "(at least 20 characters)")
    return val.strip()


def _families(h, items) -> tuple | None:
    raw = h.get("families")
    if raw is None:
        return None
    if not isinstance(raw, list) or not raw:
        raise ConfigError("hypotheses.families: expected a list of tables")
    outcomes = {"rmse", *(i.id for i in items)}
    seen, out = set(), []
    for i, f in enumerate(raw):
        where = f"hypotheses.families[{i}]"
        if not isinstance(f, dict):
            raise ConfigError(f"{where}: expected a table")
        unknown = set(f) - {"name", "hypothesis", "outcomes", "alpha", "correction", "m"}
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
        name = f.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"{where}.name: expected a non-empty string")
        hyp = f.get("hypothesis")
        if hyp not in ("H1", "H2"):
            raise ConfigError(f"{where}.hypothesis: expected 'H1' or 'H2', got {hyp!r}")
        outs = f.get("outcomes")
        if (not isinstance(outs, list) or not outs
                or any(o not in outcomes for o in outs) or len(set(outs)) != len(outs)):
            raise ConfigError(f"{where}.outcomes: expected distinct names from "
                              f"{sorted(outcomes)}, got {outs!r}")
        for o in outs:
            if (hyp, o) in seen:
                raise ConfigError(f"{where}: {hyp} on {o!r} is already in another family")
            seen.add((hyp, o))
        alpha = _num(f, "alpha", None, prob=True)
        corr = f.get("correction", "bonferroni")
        if corr not in ("bonferroni", "holm", "none"):
            raise ConfigError(f"{where}.correction: expected 'bonferroni', 'holm' or "
                              f"'none', got {corr!r}")
        m = f.get("m")
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < len(outs)):
            raise ConfigError(f"{where}.m: expected an integer ≥ the family's "
                              f"{len(outs)} tests, got {m!r}")
        out.append(TestFamily(name.strip(), hyp, tuple(outs), alpha, corr, m))
    return tuple(out)


def families_of(cfg: StudyConfig) -> tuple:
    """The study's test families: its own, else the paper's. H1 on RMSE at α_H1 with
    Bonferroni over ``bonferroni`` tests (the paper: 0.02 halved, because the data also
    serve H2); H1 on the questionnaire items at the same corrected α, Holm across the
    items; H2 on each outcome at α_H2 (each TOST its own claim)."""
    if cfg.families is not None:
        return cfg.families
    ids = tuple(i.id for i in cfg.items)
    return (TestFamily("H1 on RMSE", "H1", ("rmse",), cfg.alpha_h1, "bonferroni",
                       cfg.bonferroni),
            TestFamily("H1 on the questionnaire", "H1", ids, cfg.alpha_h1_corrected, "holm"),
            TestFamily("H2 on each outcome", "H2", ("rmse", *ids), cfg.alpha_h2, "none"))


def _view(d, default) -> str:
    val = d.get("view", default)
    if val not in VIEW_MODES:
        raise ConfigError(f"view: expected one of {list(VIEW_MODES)}, got {val!r}")
    return val


def _subject_text(where: str, val) -> str:
    if not isinstance(val, str) or not val.strip():
        raise ConfigError(f"{where}: expected a non-empty string")
    if len(val) > 5000:
        raise ConfigError(f"{where}: at most 5000 characters, got {len(val)}")
    m = _UNBLINDING.search(val)
    if m:
        raise ConfigError(f"{where}: subjects read this text; it must not name a condition "
                          f"(found {m.group(0)!r})")
    return val.strip()


def _texts(d) -> SubjectTexts:
    t = d.get("texts", {})
    if not isinstance(t, dict):
        raise ConfigError("texts: expected a table")
    fields = [f.name for f in dataclasses.fields(SubjectTexts)]
    unknown = set(t) - set(fields)
    if unknown:
        raise ConfigError(f"texts: unknown field(s) {sorted(unknown)} (known: {fields})")
    return SubjectTexts(**{k: _subject_text(f"texts.{k}", v) for k, v in t.items()})


def _input_timeout(d, default) -> float:
    val = _num(d, "input_timeout_s", default, positive=True)
    if not 0.1 <= val <= 60:
        raise ConfigError(f"input_timeout_s: expected 0.1 ≤ input_timeout_s ≤ 60 s, got {val}")
    return val


def _stale_fraction(d, default) -> float:
    val = _num(d, "max_stale_fraction", default)
    if not 0 <= val <= 1:
        raise ConfigError(f"max_stale_fraction: expected 0 ≤ max_stale_fraction ≤ 1, got {val}")
    return val


def load_config(path) -> StudyConfig:
    from study.protocol.files import load_document
    return parse_config(load_document(path, what="study config", error=ConfigError, fmt="toml"))
