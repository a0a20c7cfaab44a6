"""JSON view of a report, written atomically (temporary file, then rename)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from evagate.runtime.atomic import write_text_atomic


def _finite_or_null(value: Any) -> Any:
    # JSON has no infinity: an unbounded zeta is written as null.
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _finite_or_null(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite_or_null(item) for item in value]
    return value


def report_json(record: BaseModel) -> str:
    return json.dumps(_finite_or_null(record.model_dump(mode="python")), indent=2, sort_keys=False) + "\n"


def write_report_json(record: BaseModel, path: str | Path) -> None:
    write_text_atomic(path, report_json(record))
