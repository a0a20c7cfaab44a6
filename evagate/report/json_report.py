"""JSON view of a report, written atomically (temporary file, then rename)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from pydantic import BaseModel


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


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write to a temporary sibling and rename it into place: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_report_json(record: BaseModel, path: str | Path) -> None:
    write_text_atomic(path, report_json(record))
