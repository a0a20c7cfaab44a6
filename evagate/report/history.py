"""A ledger of gate runs (`assess --history FILE.jsonl`): one JSON record per line, appended under
an exclusive lock, so a release's J_hat and interval can be followed across runs
(`evagate report history FILE.jsonl [--plot F.png]`)."""

from __future__ import annotations

import fcntl
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from evagate.errors import InputError
from evagate.report.record import RECORD_KINDS, SCHEMA_VERSION, BatchReport, Report

MAX_LEDGER_BYTES = 256 * 1024 * 1024  # a ledger larger than this is refused, not read
MAX_LINE_BYTES = 16 * 1024 * 1024


def check_ledger(path: str | Path) -> None:
    """Before a run appends to `path`: it is absent, empty, or a regular file whose first line is
    an evagate record (a README or a data file given by mistake is not appended to)."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    if not path.is_file() or path.is_symlink():
        raise InputError("is not a regular file; a ledger is one", file=str(path), field="--history")
    with open(path, "rb") as handle:
        first = handle.readline(MAX_LINE_BYTES + 1)
    if not first.strip():
        return
    try:
        data = json.loads(first)
    except ValueError:
        data = None
    if not isinstance(data, dict) or "schema_version" not in data or str(data.get("kind")) not in RECORD_KINDS:
        raise InputError(
            "is not a ledger (its first line is not an evagate record); name a new file or a ledger",
            file=str(path),
            field="--history",
        )


def append_record(path: str | Path, record: Report | BatchReport) -> None:
    """Append one line: the record's JSON on one line. Readers never see half a line: the line is
    one write under an exclusive lock, flushed to disk before the lock is let go."""
    path = Path(path)
    line = (record.model_dump_json() + "\n").encode()
    fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        size = os.fstat(fd).st_size
        if size and os.pread(fd, 1, size - 1) != b"\n":
            line = b"\n" + line  # a ledger edited by hand may end without one: the record starts its own line
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)  # closing releases the lock


@dataclass(frozen=True)
class Entry:
    """One gated candidate of a ledger line."""

    line: int
    created: str
    report: Report


def read_ledger(path: str | Path) -> list[Entry]:
    """Every gated candidate in the ledger, in the order written (a batch line gives one entry per
    candidate). A line that is not a record of this schema is bad input, named by its number."""
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; give a ledger file", file=str(path))
    if not path.is_file():
        raise InputError("no such ledger file", file=str(path))
    if path.stat().st_size > MAX_LEDGER_BYTES:
        raise InputError(f"is larger than {MAX_LEDGER_BYTES // 2**20} MiB", file=str(path))
    entries: list[Entry] = []
    with open(path, "rb") as handle:
        for number, raw in enumerate(handle, start=1):
            where = f"line {number}"
            if len(raw) > MAX_LINE_BYTES:
                raise InputError(f"is longer than {MAX_LINE_BYTES // 2**20} MiB", file=str(path), field=where)
            if not raw.strip():
                continue
            try:
                data = json.loads(raw)
            except ValueError:  # not JSON, or not UTF-8
                raise InputError("is not a JSON record", file=str(path), field=where) from None
            if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
                raise InputError(
                    f"is not an evagate record of schema_version {SCHEMA_VERSION}", file=str(path), field=where
                )
            model = RECORD_KINDS.get(str(data.get("kind")))
            if model is None:
                raise InputError(f"has an unknown kind {data.get('kind')!r}", file=str(path), field=where)
            try:
                record = model.model_validate(data)
            except ValidationError as exc:
                first = exc.errors()[0]
                field = ".".join(str(part) for part in first["loc"])
                raise InputError(first["msg"], file=str(path), field=f"{where}: {field}") from None
            if isinstance(record, Report):
                entries.append(Entry(number, record.provenance.created, record))
            elif isinstance(record, BatchReport):
                entries += [Entry(number, record.provenance.created, report) for report in record.reports]
    return entries


def history_plot(entries: list[Entry], path: str | Path, title: str) -> Path:
    """J_hat and the suite's interval of every ledger entry, in order, beside the threshold;
    PASS green, FAIL red; an unbounded end is drawn as an arrow at the plot's edge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from evagate.report.plot import save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    finite = [v for e in entries for v in (e.report.estimate.lower, e.report.estimate.upper, e.report.estimate.j_hat)]
    finite = [v for v in finite if math.isfinite(v)] + [e.report.gate.threshold for e in entries]
    low, high = (min(finite), max(finite)) if finite else (0.0, 1.0)
    pad = 0.1 * max(high - low, 1e-3)
    bottom, top = low - pad, high + pad
    for x, entry in enumerate(entries):
        est = entry.report.estimate
        colour = "tab:green" if entry.report.passed else "tab:red"
        lower = est.lower if math.isfinite(est.lower) else bottom
        upper = est.upper if math.isfinite(est.upper) else top
        ax.plot([x, x], [lower, upper], color=colour, lw=2, alpha=0.5)
        for end, value in ((est.lower, bottom), (est.upper, top)):
            if not math.isfinite(end):
                ax.plot(x, value, marker="v" if value == bottom else "^", color=colour)
        ax.plot(x, est.j_hat, "o", color=colour)
    thresholds = sorted({e.report.gate.threshold for e in entries})
    for value in thresholds:
        ax.axhline(value, color="grey", ls="--", lw=0.8)
    handles = [
        plt.Line2D([], [], color="tab:green", marker="o", lw=2, alpha=0.7, label="PASS: J_hat and its interval"),
        plt.Line2D([], [], color="tab:red", marker="o", lw=2, alpha=0.7, label="FAIL: J_hat and its interval"),
        plt.Line2D([], [], color="grey", ls="--", lw=0.8, label="threshold"),
        plt.Line2D([], [], color="black", marker="^", ls="", label="unbounded end"),
    ]
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_ylim(bottom - pad, top + pad)
    labels = [f"{e.created[:10]}\n{Path(e.report.checkpoint.path).name.removesuffix('.ckpt')}" for e in entries]
    ax.set_xticks(range(len(entries)), labels, rotation=45, ha="right", fontsize=7)
    ax.set(xlabel="gate run (date written, candidate)", ylabel="J_hat (predicted deployment value)", title=title)
    return save_figure(fig, path)
