"""A campaign spec's validation errors for a person: each field's dotted path once, the
message, and "did you mean" for a misspelt field or parameter name. One implementation
for the CLI (lines on stderr) and the service (a 422's ``errors`` entries)."""

from __future__ import annotations

import difflib
from typing import Any, Sequence


def names_at(loc: Sequence[Any]) -> list[str]:
    """The field names a spec accepts at ``loc`` (a pydantic error location); parameter
    names where the location is a parameter-keyed table."""
    from pydantic import BaseModel

    from gimbal_mc.engine.params import PARAMETER_NAMES
    from gimbal_mc.jobs.spec import CampaignSpec

    model: Any = CampaignSpec
    for part in loc:
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            return []
        ann = fields[part].annotation
        # the first pydantic model among the annotation's arguments (Optional[X], X | None)
        candidates = [ann, *getattr(ann, "__args__", ())]
        model = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if model is None:
            return list(PARAMETER_NAMES) if part in ("dispersions", "nominal", "parameters") else []
    return list(getattr(model, "model_fields", {}))


def spec_errors(errors: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's ``exc.errors()`` as ``{"field", "message", "type"}`` (plus ``suggestion``,
    the closest known name's dotted path, for an unknown field or parameter). The message
    does not repeat the field (the spec's own checks start theirs with it)."""
    out = []
    for err in errors:
        loc = tuple(err["loc"])
        field = ".".join(str(x) for x in loc)
        msg = str(err["msg"])
        if field and msg.startswith(field + ": "):
            msg = msg[len(field) + 2:]
        entry: dict[str, Any] = {"field": field, "message": msg, "type": err["type"]}
        if err["type"] in ("extra_forbidden", "unknown_parameter") and loc:
            known = names_at(loc[:-1])
            if err["type"] == "unknown_parameter" and not known:
                from gimbal_mc.engine.params import PARAMETER_NAMES

                known = list(PARAMETER_NAMES)
            close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
            if close:
                entry["suggestion"] = ".".join(str(x) for x in (*loc[:-1], close[0]))
                entry["message"] = msg + f"; did you mean {entry['suggestion']!r}?"
        ctx = err.get("ctx")
        if ctx:
            entry["allowed"] = {k: v for k, v in ctx.items() if isinstance(v, (int, float, str, bool))}
        out.append(entry)
    return out


def spec_error_lines(exc) -> list[str]:
    """One line per validation error of ``exc`` (a pydantic ValidationError): "field: message"."""
    return [f"{e['field']}: {e['message']}" if e["field"] else e["message"] for e in spec_errors(exc.errors())]
