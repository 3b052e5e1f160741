"""The study configuration (TOML): its protocol fields (durations, conditions, courses, input
tuning, view) here, its hypotheses in :mod:`.hypotheses`, what subjects read in :mod:`.texts`.
``lisc study init FILE`` writes :data:`DEFAULT_TOML`."""
from __future__ import annotations

import dataclasses

from controllers.references import TRAJECTORY_TYPES
from controllers.runtime import CONDITIONS
from study.protocol.enrolment import Enrolment, Screening, parse_enrolment
from study.protocol.fields import ConfigError, bounds, number
from study.protocol.hypotheses import (DEFAULT_BOUNDS_JUSTIFICATION, TestFamily, parse_families,
                                       parse_justification)
from study.protocol.texts import (PAPER_ITEMS, QuestionItem, SubjectTexts, parse_texts,
                                  subject_text)

__all__ = ["StudyConfig", "load_config", "parse_config", "DEFAULT_TOML", "VIEW_MODES"]

#: Who decides the subject's view: fixed top-down, fixed chase, or the subject (a switch
#: on the page; every switch is in the audit log and in each sample's ``view``).
VIEW_MODES = ("top", "chase", "subject-choice")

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
    enrolment: Enrolment = Enrolment()      # an online study's public link (off: a lab's)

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
        e = d.get("enrolment")
        d["enrolment"] = Enrolment() if e is None else Enrolment(
            **{**e, "keep_params": tuple(e.get("keep_params", ())),
               "screening": Screening(**e["screening"]) if e.get("screening") else None})
        if d.get("families") is not None:
            d["families"] = tuple(TestFamily(**{**f, "outcomes": tuple(f["outcomes"])})
                                  for f in d["families"])
        for k in ("conditions", "trajectories", "tost_rmse", "tost_items"):
            d[k] = tuple(d[k])
        return cls(**d)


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

# An online study: one public enrolment link (/join/<key>, on the dashboard) instead of a
# personal link per subject added by hand. The participant id comes from the platform's
# query parameter; the same id returns to the same session. Presets: "prolific"
# (PROLIFIC_PID, STUDY_ID, SESSION_ID), "mturk" (workerId, assignmentId, hitId), "sona" (id).
# [enrolment]
# open = true
# platform = "prolific"
# quota = 30                    # complete subjects that close the link
# completion_url = "https://app.prolific.com/submissions/complete?cc={code}"
# no_code_url = "https://app.prolific.com/submissions/complete?cc=NOCODE"
# abandon_after_min = 30        # no page heard for this long: abandoned, slot freed
# The browser and device check before consent (a person who fails takes no slot):
# [enrolment.screening]
# webgl = true
# min_width = 1024
# min_height = 600
# input = "keyboard"            # or "gamepad", "either"
# min_fps = 20
'''


def parse_config(data: dict) -> StudyConfig:
    """A :class:`StudyConfig` from a parsed TOML document."""
    base = StudyConfig()
    known = {"name", "seed", "conditions", "controllers", "v", "trajectories",
             "familiarisation_s", "run_s", "hypotheses", "items", "input_timeout_s",
             "max_stale_fraction", "view", "texts", "enrolment"}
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
        v = number(data, "v", None, positive=True)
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
                subject_text(f"items[{i}].{f}", it[f])
            lo, hi = it.get("min", 0), it.get("max", 10)
            if not (isinstance(lo, int) and isinstance(hi, int) and lo < hi):
                raise ConfigError(f"items[{i}]: expected integer min < max")
            items.append(QuestionItem(it["id"], it["text"], it["low"], it["high"], lo, hi))
        if len({i.id for i in items}) != len(items):
            raise ConfigError("items: ids must be unique")
        items = tuple(items)
    return StudyConfig(
        name=name.strip(), seed=seed, conditions=conds, controllers=ctrl, v=v,
        trajectories=trajs, familiarisation_s=number(data, "familiarisation_s",
                                                   base.familiarisation_s, positive=True),
        run_s=number(data, "run_s", base.run_s, positive=True), items=items,
        alpha_h1=number(h, "alpha_h1", base.alpha_h1, prob=True), bonferroni=bonf,
        alpha_h2=number(h, "alpha_h2", base.alpha_h2, prob=True),
        tost_rmse=bounds(h, "tost_rmse", base.tost_rmse),
        tost_items=bounds(h, "tost_items", base.tost_items),
        bounds_justification=parse_justification(h, base.tost_rmse, base.tost_items),
        families=parse_families(h, items),
        input_timeout_s=_input_timeout(data, base.input_timeout_s),
        max_stale_fraction=_stale_fraction(data, base.max_stale_fraction),
        view=_view(data, base.view), texts=parse_texts(data),
        enrolment=parse_enrolment(data))


def _view(d, default) -> str:
    val = d.get("view", default)
    if val not in VIEW_MODES:
        raise ConfigError(f"view: expected one of {list(VIEW_MODES)}, got {val!r}")
    return val


def _input_timeout(d, default) -> float:
    val = number(d, "input_timeout_s", default, positive=True)
    if not 0.1 <= val <= 60:
        raise ConfigError(f"input_timeout_s: expected 0.1 ≤ input_timeout_s ≤ 60 s, got {val}")
    return val


def _stale_fraction(d, default) -> float:
    val = number(d, "max_stale_fraction", default)
    if not 0 <= val <= 1:
        raise ConfigError(f"max_stale_fraction: expected 0 ≤ max_stale_fraction ≤ 1, got {val}")
    return val


def load_config(path) -> StudyConfig:
    from study.protocol.files import load_document
    return parse_config(load_document(path, what="study config", error=ConfigError, fmt="toml"))
