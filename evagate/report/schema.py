"""The JSON Schema of every record a command writes (`evagate report schema`), generated from the
records themselves, so it cannot drift from what `--json` writes."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from evagate.report.record import RECORD_KINDS, SCHEMA_VERSION

# A float field may hold +inf, -inf or NaN, which JSON writes as these strings.
NON_FINITE = ["Infinity", "-Infinity", "NaN"]


def _with_non_finite(node: Any) -> Any:
    """Every `{"type": "number"}` also admits the non-finite strings."""
    if isinstance(node, list):
        return [_with_non_finite(item) for item in node]
    if not isinstance(node, dict):
        return node
    node = {key: _with_non_finite(value) for key, value in node.items()}
    if node.get("type") == "number":
        rest = {key: value for key, value in node.items() if key not in ("type", "minimum", "maximum")}
        number = {key: node[key] for key in ("type", "minimum", "maximum") if key in node}
        return {**rest, "anyOf": [number, {"enum": NON_FINITE}]}
    return node


def record_schema(kind: str | None = None) -> dict[str, Any]:
    """The schema of one record kind (`RECORD_KINDS`), or of any record (`oneOf`, by `kind`)."""
    kinds = [kind] if kind is not None else list(RECORD_KINDS)
    models: list[tuple[type[BaseModel], Literal["serialization"]]] = [
        (RECORD_KINDS[name], "serialization") for name in kinds
    ]
    refs, defs = models_json_schema(models, ref_template="#/$defs/{model}")
    choices = [refs[model] for model in models]
    schema: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"evagate {kind or 'record'} (schema_version {SCHEMA_VERSION})",
    }
    schema |= choices[0] if len(choices) == 1 else {"oneOf": choices}
    schema["$defs"] = defs.get("$defs", {})
    return _with_non_finite(schema)
