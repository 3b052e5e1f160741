"""What a subject reads: the questionnaire items, the texts of their pages (the study's own
or defaults stating its numbers), and the rule that no such text names a condition."""
from __future__ import annotations

import dataclasses
import re

from study.protocol.fields import ConfigError

__all__ = ["QuestionItem", "PAPER_ITEMS", "SubjectTexts", "subject_texts", "subject_text",
           "parse_texts"]

#: Words that would unblind a subject (the condition codes and their long names); no text
#: a subject reads may contain them.
_UNBLINDING = re.compile(r"(?<![A-Za-z0-9_])(NC|FISC|LISC|FI|LI)(?![A-Za-z0-9_])|"
                         r"non-cooperative|full information|limited information", re.I)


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
class SubjectTexts:
    """The texts of the subject's pages (plain text; a blank line starts a paragraph).
    None: a default written from the study's own numbers (:func:`subject_texts`)."""

    consent: str | None = None
    instructions: str | None = None
    questionnaire: str | None = None     # above the questionnaire's items
    done: str | None = None              # the last page


def _about(seconds: float) -> str:
    s = float(seconds)
    if s < 120:
        return f"{round(s)} seconds"
    return f"{round(s / 60)} minutes"


def subject_texts(cfg) -> dict:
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


def subject_text(where: str, val) -> str:
    if not isinstance(val, str) or not val.strip():
        raise ConfigError(f"{where}: expected a non-empty string")
    if len(val) > 5000:
        raise ConfigError(f"{where}: at most 5000 characters, got {len(val)}")
    m = _UNBLINDING.search(val)
    if m:
        raise ConfigError(f"{where}: subjects read this text; it must not name a condition "
                          f"(found {m.group(0)!r})")
    return val.strip()


def parse_texts(d) -> SubjectTexts:
    t = d.get("texts", {})
    if not isinstance(t, dict):
        raise ConfigError("texts: expected a table")
    fields = [f.name for f in dataclasses.fields(SubjectTexts)]
    unknown = set(t) - set(fields)
    if unknown:
        raise ConfigError(f"texts: unknown field(s) {sorted(unknown)} (known: {fields})")
    return SubjectTexts(**{k: subject_text(f"texts.{k}", v) for k, v in t.items()})
