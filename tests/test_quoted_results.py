"""The measured gate table the README and docs/certification.md quote is the one
`benchmarks/gate_accuracy.py` wrote: every designed gate's coverage, false accepts and rejects,
Spearman, interval width and assessment cost, read from `benchmarks/results/gate-accuracy.md`."""

from __future__ import annotations

import re

import pytest

from conftest import ROOT

RESULTS = ROOT / "benchmarks" / "results" / "gate-accuracy.md"
# the name each document gives an environment -> its section in the results file
SECTIONS = {
    "Breakout": "breakout",
    "Asterix": "asterix",
    "Freeway": "freeway",
    "SpaceInvaders": "spaceinvaders",
    "Reacher (Brax)": "reacher",
    "CartPole": "cartpole",
    "CartPole (gymnax)": "cartpole",
}
COUNT = re.compile(r"\((\d+/\d+)\)")


def count(cell: str) -> str:
    """`0.05 (1/20)` -> `1/20`."""
    match = COUNT.search(cell)
    assert match is not None, cell
    return match.group(1)


def cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def measured() -> dict[str, dict[str, str]]:
    """Each section's designed gate at the suite's threshold with the conformal interval."""
    text = RESULTS.read_text()
    found: dict[str, dict[str, str]] = {}
    for section in re.split(r"^## ", text, flags=re.MULTILINE)[1:]:
        name = section.splitlines()[0].strip()
        cost = re.search(r"Designed suite `[^`]+`: .*?\(assessment cost ([\d.]+%)\)", section)
        row = next(
            (
                cells(line)
                for line in section.splitlines()
                if line.startswith("| suite (") and "| designed suite + its zoo gate, conformal |" in line
            ),
            None,
        )
        if cost is None or row is None:
            continue
        found[name] = {
            "coverage": row[2],
            "false accepts": count(row[3]),
            "false rejects": count(row[4]),
            "spearman": row[5],
            "width": row[7],
            "cost": cost.group(1),
        }
    return found


def quoted_rows(path, marker: str) -> list[list[str]]:
    """The table rows of `path` that quote a designed gate (README: the first table after its
    "What a gate promises" heading; docs: rows naming `designed suite +`)."""
    lines = path.read_text().splitlines()
    if marker == "readme":
        start = next(i for i, line in enumerate(lines) if line.startswith("## What a gate promises"))
        table = []
        for line in lines[start:]:
            if line.startswith("| "):
                table.append(line)
            elif table:
                break
        return [cells(line) for line in table[2:]]
    return [cells(line) for line in lines if line.startswith("| ") and "| designed suite + `" in line]


def test_readme_quotes_the_measured_gate_table():
    results = measured()
    rows = quoted_rows(ROOT / "README.md", "readme")
    assert len(rows) == 6, rows
    for env, coverage, false_accepts, false_rejects, spearman, width, cost in rows:
        m = results[SECTIONS[env]]
        quoted = (coverage, false_accepts, false_rejects, spearman, width, cost)
        expected = (
            m["coverage"],
            m["false accepts"],
            m["false rejects"],
            m["spearman"],
            f"{round(100 * float(m['width']))}%",
            m["cost"],
        )
        assert quoted == expected, f"README's {env} row: {quoted}, gate-accuracy.md: {expected}"


@pytest.mark.parametrize("doc", ["docs/certification.md"])
def test_docs_quote_the_measured_gate_table(doc):
    results = measured()
    rows = quoted_rows(ROOT / doc, "docs")
    assert {SECTIONS[row[0]] for row in rows} == set(results), rows
    for env, _, coverage, false_accepts, false_rejects, spearman, width, cost in rows:
        m = results[SECTIONS[env]]
        quoted = (coverage, false_accepts, false_rejects, spearman, width, cost)
        expected = (m["coverage"], m["false accepts"], m["false rejects"], m["spearman"], m["width"], m["cost"])
        assert quoted == expected, f"{doc}'s {env} row: {quoted}, gate-accuracy.md: {expected}"
