"""Request bodies and websocket messages (pydantic): everything a client sends is validated."""
from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from study.protocol.service import AGE_RANGE, CODE_MAX, GENDER_MAX

__all__ = ["InputMessage", "StartMessage", "PingMessage", "ClientMessage", "QuestionnaireIn",
           "FinalIn", "SubjectCreate", "StudyCreate", "ReasonIn", "LoginIn", "SeekIn",
           "SubjectStateOut", "OkOut", "QuestionnaireOut", "NEUTRAL_LABEL"]


class _Strict(BaseModel):
    # Strict: no coercion of wrong types ("0.5" or true for a number); unknown keys refused.
    model_config = ConfigDict(extra="forbid", strict=True)


class InputMessage(_Strict):
    type: Literal["input"]
    axes: tuple[float, float]
    device: Literal["keyboard", "gamepad", "none"] = "keyboard"
    # Optional sequence number; the state messages echo the last one applied as ``ack``,
    # so a client can measure input-to-state latency.
    seq: int | None = Field(default=None, ge=0, le=2**53)

    @field_validator("axes")
    @classmethod
    def _range(cls, v):
        for a in v:
            if not math.isfinite(a) or not -1.0 <= a <= 1.0:
                raise ValueError("axes must be finite numbers in [-1, 1]")
        return v


class StartMessage(_Strict):
    type: Literal["start"]


class PingMessage(_Strict):
    type: Literal["ping"]


class ViewMessage(_Strict):
    type: Literal["view"]
    mode: Literal["top", "chase"]


ClientMessage = Annotated[Union[InputMessage, StartMessage, PingMessage, ViewMessage],
                          Field(discriminator="type")]


class QuestionnaireIn(_Strict):
    answers: dict[str, int]
    notes: str = Field(default="", max_length=5000)


class FinalIn(_Strict):
    notes: str = Field(default="", max_length=5000)


class SubjectCreate(_Strict):
    # the limits are the enrolment's own (study.protocol.service); the API adds the pattern
    code: str = Field(min_length=1, max_length=CODE_MAX, pattern=r"^[A-Za-z0-9_.\-]+$")
    age: int | None = Field(default=None, ge=AGE_RANGE[0], le=AGE_RANGE[1])
    gender: str | None = Field(default=None, max_length=GENDER_MAX)


class StudyCreate(_Strict):
    config_toml: str | None = Field(default=None, max_length=100_000)


class ReasonIn(_Strict):
    reason: str = Field(min_length=1, max_length=500)


class LoginIn(_Strict):
    token: str = Field(min_length=1, max_length=256)


class SeekIn(_Strict):
    k: int = Field(ge=0)


# -- what the subject's browser receives -----------------------------------------------
# The blinding holds by type: no subject response has a field that could carry a condition
# (no condition, order, mapping or trajectory), and the one label is a neutral one.

#: the only label a subject sees ("Controller A" …; study.blinding draws them)
NEUTRAL_LABEL = r"^Controller [A-Z]$"


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ItemOut(_Out):
    id: str
    text: str
    low: str
    high: str
    min: int
    max: int


class SubjectTextsOut(_Out):
    consent: str
    instructions: str
    questionnaire: str
    done: str


class SubjectStateOut(_Out):
    step: Literal["consent", "instructions", "familiarisation", "run", "questionnaire",
                  "final", "done"]
    run: int
    n_runs: int
    label: str | None = Field(default=None, pattern=NEUTRAL_LABEL)
    duration_s: float
    viewer_key: str | None
    active: bool
    texts: SubjectTextsOut
    view_choice: bool
    items: list[ItemOut] | None = None
    #: the experimenter withdrew the subject: the page ends the session in its own words
    withdrawn: bool = False


class OkOut(_Out):
    ok: bool


class QuestionnaireOut(OkOut):
    created: bool
