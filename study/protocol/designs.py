"""Loading the controller set a study runs from a design JSON (written by ``lisc design``)."""
from __future__ import annotations

from controllers import ControllerSet, PAPER_PARAMS, VMParams, published_controller_set

from study.protocol.files import load_document

__all__ = ["DesignFileError", "load_controller_set"]


class DesignFileError(ValueError):
    """The design file is missing, unreadable or malformed (the message says which)."""


def load_controller_set(spec: str | None, *,
                        v: float | None = None) -> tuple[ControllerSet, VMParams]:
    """``(ControllerSet, VMParams)`` from ``spec``.

    ``spec`` is ``None`` or ``"published"`` (the paper's printed gains at the paper set,
    or at ``v``), or the path of a design JSON whose ``controllers`` block is used with its
    ``params``.
    """
    if spec in (None, "published"):
        params = PAPER_PARAMS if v is None else VMParams(**{**PAPER_PARAMS.to_dict(), "v": v})
        return published_controller_set(params), params
    data = load_document(spec, what="design file", error=DesignFileError)
    if not isinstance(data, dict) or "controllers" not in data:
        raise DesignFileError(f"design file {spec} has no 'controllers' block "
                              "(write it with `lisc design`)")
    try:
        cs = ControllerSet.from_dict(data["controllers"])
        params = VMParams.from_dict(data.get("params", {}))
    except ValueError as exc:
        raise DesignFileError(f"design file {spec}: {exc}") from None
    if v is not None and abs(v - params.v) > 1e-12:
        raise DesignFileError(f"design file {spec} was designed for v = {params.v}, not {v}: "
                              "rerun `lisc design --v`")
    return cs, params
