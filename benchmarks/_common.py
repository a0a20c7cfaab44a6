"""What the benchmark scripts share: the repository's paths, mean ± standard error, cached JSON
results, atomic writes of result files, the commit a process runs, and timing updates in
alternating chunks."""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"  # committed: tables and figures, each with its command


def write_text(path: Path, text: str) -> None:
    """Write a result file atomically (a temporary sibling renamed into place), creating its folder."""
    from evagate.runtime.atomic import write_text_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)


def write_json(path: Path, value: Any, indent: int = 2) -> None:
    write_text(path, json.dumps(value, indent=indent) + "\n")


def cached_json(path: Path, make: Callable[[], Any]) -> Any:
    """`make()`'s value, computed once and kept at `path`: a rerun of a killed benchmark resumes."""
    if path.exists():
        return json.loads(path.read_text())
    value = make()
    write_json(path, value, indent=1)
    return value


def finished_cells(runs: Path, pattern: str, committed: Path | None) -> list[dict]:
    """The results of every finished cell whose folder name matches `pattern`: `runs/NAME/result.json`,
    else the committed copy `committed/NAME.json` (a fresh checkout has only those), by name."""
    found = {p.parent.name: p for p in runs.glob(f"{pattern}/result.json")}
    if committed is not None:
        for p in committed.glob(f"{pattern}.json"):
            found.setdefault(p.stem, p)
    return [json.loads(found[name].read_text()) for name in sorted(found)]


def standard_error(values: Sequence[float]) -> float:
    """Sample standard deviation / sqrt(n); 0 for fewer than two values."""
    values = np.asarray(values, np.float64)
    return float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def mean_se(values: Sequence[float], digits: int = 3) -> str:
    """ "mean ± standard error" (over seeds, as the paper reports); one value alone; "-" for none."""
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{values.mean():.{digits}f} ± {standard_error(values):.{digits}f}"


def fqe_convergence_line(records: Sequence[dict], unit: str, unrecorded: str) -> str:
    """How many of `records` (dicts with "fqe_converged" and "fqe_backups") had FQE converge;
    `unit` names them ("fits", "cells"); `unrecorded` is the line when none records it."""
    recorded = [r for r in records if r.get("fqe_converged") is not None]
    if not recorded:
        return unrecorded
    backups = sorted(int(r["fqe_backups"]) for r in recorded)
    return (
        f"FQE converged (a backup moved J by at most 0.1%) in {sum(bool(r['fqe_converged']) for r in recorded)} of"
        f" the {len(recorded)} {unit} that record it ({backups[0]}-{backups[-1]} backups)"
        + (f"; {len(records) - len(recorded)} {unit} did not record it." if len(recorded) < len(records) else ".")
    )


def timed(step: Callable, carry: Any, updates: int) -> tuple[Any, float]:
    """`updates` calls of `step` (carry -> (carry, ...)) from `carry` -> (the last carry, seconds)."""
    import jax

    start = time.perf_counter()
    for _ in range(updates):
        carry = step(carry)[0]
    jax.block_until_ready(carry)
    return carry, time.perf_counter() - start


def alternating_seconds(steps: dict[str, tuple[Callable, Any]], rounds: int, chunk: int) -> dict[str, list[float]]:
    """Each compiled step (name -> (step, carry)) timed for `chunk` updates per round, in turn, the order
    reversed every other round, so that a slow minute of the machine falls on all of them alike ->
    {name: seconds per round}. `steps` keeps each one's last carry."""
    seconds: dict[str, list[float]] = {name: [] for name in steps}
    for round_index in range(rounds):
        for name in list(steps) if round_index % 2 == 0 else list(reversed(steps)):
            step, carry = steps[name]
            carry, elapsed = timed(step, carry, chunk)
            steps[name] = (step, carry)
            seconds[name].append(elapsed)
    return seconds


@functools.cache
def git_commit() -> str:
    """The checkout's commit (short) when this process first asked, which `main` does as it starts:
    the code the process imported trains its cells, whatever is committed meanwhile. Recorded with
    each grid cell; "unknown" outside a git checkout."""
    import subprocess

    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip()
