"""An online study's enrolment (the study config's ``[enrolment]`` table): one public link
that enrols whoever opens it through the same allocation as the dashboard's Add subject,
the recruitment platform's participant id that brings a returning person back to their own
session, a quota of complete subjects that closes the link, and the completion code and
redirect at the end. A study without the table is a lab study: nothing here is on.

Presets name the platforms' own query parameters (what their study settings append to the
link): Prolific ``PROLIFIC_PID``, ``STUDY_ID``, ``SESSION_ID``; MTurk ``workerId``,
``assignmentId``, ``hitId``; SONA ``id``.
"""
from __future__ import annotations

import dataclasses
import re
import secrets

from study.protocol.fields import ConfigError

__all__ = ["Enrolment", "Screening", "PRESETS", "parse_enrolment", "participant_id_problem",
           "new_completion_code", "completion_link", "screening_problems", "INPUTS",
           "participant_hash"]

#: which input device a study needs (``either``: a keyboard or a gamepad)
INPUTS = ("keyboard", "gamepad", "either")

#: platform -> (the participant id's parameter, the other parameters kept)
PRESETS = {
    "prolific": ("PROLIFIC_PID", ("STUDY_ID", "SESSION_ID")),
    "mturk": ("workerId", ("assignmentId", "hitId")),
    "sona": ("id", ()),
}

_PARAM = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]{0,63}")
#: what a platform's participant id may hold (Prolific's are 24 hex digits, MTurk's 12–14
#: capitals and digits): printable, no spaces, at most 128 characters
_ID = re.compile(r"[A-Za-z0-9_.:@+-]{1,128}")
#: completion codes leave out letters read as others (I, L, O, U) and the digits 0 and 1
_CODE_ALPHABET = "ABCDEFGHJKMNPQRSTVWXYZ23456789"


@dataclasses.dataclass(frozen=True)
class Screening:
    """The browser and device check before consent (``[enrolment.screening]``): what the
    page measures and the least the study needs. A person who fails is recorded as screened
    out with the figures and never takes an allocation slot."""
    webgl: bool = True          # the 3D view needs WebGL
    min_width: int = 1024       # px of the browser's viewport
    min_height: int = 600
    input: str = "keyboard"     # one of INPUTS: the device the person must press a key on
    min_fps: float = 20.0       # frames per second of the study's 3D view over 3 s


@dataclasses.dataclass(frozen=True)
class Enrolment:
    open: bool = False                  # the study has a public enrolment link
    platform: str | None = None         # a preset of PRESETS, or None (the fields below)
    id_param: str = "PROLIFIC_PID"      # the query parameter with the participant id
    require_id: bool = True             # no id: the page says which parameter is missing
    keep_params: tuple = ("STUDY_ID", "SESSION_ID")   # other query parameters stored
    quota: int | None = None            # complete subjects that close the link
    completion_url: str | None = None   # where the done page sends them; {code} is filled
    no_code_url: str | None = None      # ... those who withdrew (the platform's no-code path)
    abandon_after_min: float = 30.0     # no page heard for this long: abandoned (slot freed)
    screening: Screening | None = None  # the check before consent (None: none)


def _url(val, key: str) -> str | None:
    if val is None:
        return None
    if not isinstance(val, str) or not re.fullmatch(r"https?://[^\s<>\"']{1,500}", val):
        raise ConfigError(f"enrolment.{key}: expected an http(s):// address, got {val!r}")
    if val.count("{") != val.count("{code}") or val.count("}") != val.count("{code}"):
        raise ConfigError(f"enrolment.{key}: only {{code}} may stand in braces")
    return val


def parse_enrolment(d: dict) -> Enrolment:
    """The ``[enrolment]`` table (absent: a lab study)."""
    e = d.get("enrolment")
    if e is None:
        return Enrolment()
    if not isinstance(e, dict):
        raise ConfigError("enrolment: expected a table")
    unknown = set(e) - {f.name for f in dataclasses.fields(Enrolment)}
    if unknown:
        raise ConfigError(f"enrolment: unknown field(s) {sorted(unknown)}")
    base = Enrolment()
    platform = e.get("platform")
    if platform is not None and platform not in PRESETS:
        raise ConfigError(f"enrolment.platform: expected one of {sorted(PRESETS)}, got "
                          f"{platform!r}")
    id_param, keep = PRESETS.get(platform, (base.id_param, base.keep_params))
    id_param = e.get("id_param", id_param)
    keep = e.get("keep_params", keep)
    if not isinstance(id_param, str) or not _PARAM.fullmatch(id_param):
        raise ConfigError(f"enrolment.id_param: expected a query parameter's name, got "
                          f"{id_param!r}")
    if not isinstance(keep, (list, tuple)) or not all(
            isinstance(k, str) and _PARAM.fullmatch(k) for k in keep) or len(keep) > 16:
        raise ConfigError("enrolment.keep_params: expected at most 16 query parameter names")
    for key in ("open", "require_id"):
        if not isinstance(e.get(key, getattr(base, key)), bool):
            raise ConfigError(f"enrolment.{key}: expected true or false")
    idle = e.get("abandon_after_min", base.abandon_after_min)
    if isinstance(idle, bool) or not isinstance(idle, (int, float)) or not 1 <= idle <= 1440:
        raise ConfigError(f"enrolment.abandon_after_min: expected 1 to 1440 minutes, got "
                          f"{idle!r}")
    screening = _screening(e.get("screening"))
    quota = e.get("quota")
    if quota is not None and (isinstance(quota, bool) or not isinstance(quota, int)
                              or quota < 1):
        raise ConfigError(f"enrolment.quota: expected a whole number ≥ 1, got {quota!r}")
    return Enrolment(open=e.get("open", base.open), platform=platform, id_param=id_param,
                     require_id=e.get("require_id", base.require_id),
                     keep_params=tuple(k for k in keep if k != id_param), quota=quota,
                     completion_url=_url(e.get("completion_url"), "completion_url"),
                     no_code_url=_url(e.get("no_code_url"), "no_code_url"),
                     abandon_after_min=float(idle), screening=screening)


def _screening(t) -> Screening | None:
    if t is None:
        return None
    if not isinstance(t, dict):
        raise ConfigError("enrolment.screening: expected a table")
    unknown = set(t) - {f.name for f in dataclasses.fields(Screening)}
    if unknown:
        raise ConfigError(f"enrolment.screening: unknown field(s) {sorted(unknown)}")
    b = Screening()
    webgl = t.get("webgl", b.webgl)
    if not isinstance(webgl, bool):
        raise ConfigError("enrolment.screening.webgl: expected true or false")
    sizes = {}
    for k, hi in (("min_width", 7680), ("min_height", 4320)):
        v = t.get(k, getattr(b, k))
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
            raise ConfigError(f"enrolment.screening.{k}: expected 0 to {hi} px, got {v!r}")
        sizes[k] = v
    dev = t.get("input", b.input)
    if dev not in INPUTS:
        raise ConfigError(f"enrolment.screening.input: expected one of {list(INPUTS)}, got "
                          f"{dev!r}")
    fps = t.get("min_fps", b.min_fps)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 <= fps <= 240:
        raise ConfigError(f"enrolment.screening.min_fps: expected 0 to 240, got {fps!r}")
    return Screening(webgl=webgl, input=dev, min_fps=float(fps), **sizes)


def screening_problems(cfg: Screening, figures: dict) -> list[str]:
    """What the measured ``figures`` (``webgl``, ``width``, ``height``, ``input``, ``fps``)
    lack for the study, each as a sentence that says what would work; [] if they pass."""
    out = []
    if cfg.webgl and figures.get("webgl") is not True:
        out.append("This browser does not show 3D graphics (WebGL is off or missing). A "
                   "current Chrome, Firefox, Edge or Safari on a computer shows them; "
                   "switch on hardware acceleration in its settings if it is off.")
    w, h = figures.get("width"), figures.get("height")
    if not (isinstance(w, (int, float)) and isinstance(h, (int, float))) or \
            w < cfg.min_width or h < cfg.min_height:
        out.append(f"The browser window is too small ({w} × {h} pixels; the study needs at "
                   f"least {cfg.min_width} × {cfg.min_height}). Use a computer rather than a "
                   "phone, and make the window larger or full screen.")
    dev = figures.get("input")
    ok_dev = dev in ("keyboard", "gamepad") if cfg.input == "either" else dev == cfg.input
    if not ok_dev:
        need = {"keyboard": "a keyboard (press the → arrow key when asked)",
                "gamepad": "a gamepad (press one of its buttons when asked)",
                "either": "a keyboard or a gamepad (press a key or a button when asked)"}
        out.append(f"The study is steered with {need[cfg.input]}.")
    fps = figures.get("fps")
    if cfg.webgl and figures.get("webgl") is True and cfg.min_fps > 0 and \
            (not isinstance(fps, (int, float)) or fps < cfg.min_fps):
        if isinstance(fps, (int, float)):
            out.append(f"The 3D view runs too slowly on this device ({fps:g} frames a second; "
                       f"the study needs {cfg.min_fps:.0f}). Close other programs and tabs, "
                       "or use a faster computer.")
        else:
            out.append("The 3D view did not start on this device. A current Chrome, Firefox, "
                       "Edge or Safari on a computer shows it; check the connection and try "
                       "again.")
    return out


def participant_id_problem(text: str | None, param: str) -> str | None:
    """Why ``text`` is not a participant id (None if it is one)."""
    if text is None or text == "":
        return f"This link needs your participant id (the parameter {param} of the link " \
               "your study platform gave you). Please open the study from the platform."
    if not _ID.fullmatch(text):
        return f"The participant id in this link ({param}) is not one a study platform " \
               "gives (at most 128 letters, digits and . _ : @ + -)."
    return None


def participant_hash(key: str | None, participant_id: str | None) -> str | None:
    """A platform id as the export and the audit log hold it: HMAC-SHA256 keyed with the
    study's secret (kept in its database, never exported), 16 hex digits."""
    if participant_id is None or key is None:
        return None
    import hashlib
    import hmac
    return hmac.new(bytes.fromhex(key), participant_id.encode(), hashlib.sha256).hexdigest()[:16]


def new_completion_code() -> str:
    """A random 8-character completion code (30 symbols: about 40 bits)."""
    return "".join(secrets.choice(_CODE_ALPHABET) for _ in range(8))


def completion_link(template: str | None, code: str | None) -> str | None:
    """The completion address with the subject's code filled in."""
    if template is None:
        return None
    from urllib.parse import quote
    return template.replace("{code}", quote(code or "", safe=""))
