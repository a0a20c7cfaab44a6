"""JSON view of a record, written atomically (temporary file, then rename)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel

from evagate.runtime.atomic import write_text_atomic


def report_json(record: BaseModel) -> str:
    """Indented JSON; +inf, -inf and NaN as the strings "Infinity", "-Infinity" and "NaN"."""
    return record.model_dump_json(indent=2) + "\n"


def write_report_json(record: BaseModel, path: str | Path) -> None:
    write_text_atomic(path, report_json(record))
