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
    "Ant (Brax)": "ant",
    "HalfCheetah (Brax)": "halfcheetah",
    "CartPole": "cartpole",
    "CartPole (gymnax)": "cartpole",
}
COUNT = re.compile(r"\((\d+/\d+)\)")


def groups(pattern: re.Pattern[str], text: str) -> tuple[str, ...]:
    """The groups of `pattern`'s first match in `text` (the test fails where there is none)."""
    match = pattern.search(text)
    assert match is not None, (pattern.pattern, text)
    return match.groups()


def count(cell: str) -> str:
    """`0.05 (1/20)` -> `1/20`."""
    return groups(COUNT, cell)[0]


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


def readme_rows() -> list[list[str]]:
    """The README's measured table: the first table after its "What a gate promises" heading."""
    lines = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## What a gate promises"))
    table: list[str] = []
    for line in lines[start:]:
        if line.startswith("| "):
            table.append(line)
        elif table:
            break
    return [cells(line) for line in table[2:]]


def expected(m: dict[str, str], width: str) -> tuple[str, ...]:
    """A designed gate's measured numbers in a document's column order (its width in its own form)."""
    return (m["coverage"], m["false accepts"], m["false rejects"], m["spearman"], width, m["cost"])


def test_readme_quotes_the_measured_gate_table():
    results = measured()
    rows = readme_rows()
    assert len(rows) == 8, rows
    for env, *numbers in rows:
        m = results[SECTIONS[env]]
        percent = f"{round(100 * float(m['width']))}%"
        assert tuple(numbers) == expected(m, percent), f"README's {env} row against gate-accuracy.md"


@pytest.mark.parametrize("doc", ["docs/certification.md"])
def test_docs_quote_the_measured_gate_table(doc):
    results = measured()
    lines = (ROOT / doc).read_text().splitlines()
    rows = [cells(line) for line in lines if line.startswith("| ") and "| designed suite + `" in line]
    assert {SECTIONS[row[0]] for row in rows} == set(results), rows
    for env, _, *numbers in rows:
        m = results[SECTIONS[env]]
        assert tuple(numbers) == expected(m, m["width"]), f"{doc}'s {env} row against gate-accuracy.md"


BRAX = ROOT / "benchmarks" / "results" / "brax.md"
BRAX_ENVS = ("reacher", "ant", "halfcheetah")
RATIO = re.compile(r"^([\d.]+) \((\w+)\)$")


def mean(cell: str) -> str:
    """`0.21 ± 0.08` -> `0.21`."""
    return cell.split("±")[0].strip()


def brax_measured() -> dict[str, dict[str, str]]:
    """Per environment, from brax.md: seeds, the predictor's and the best OPE estimator's mean
    errors, their ratio and estimator, EvA-RL's return over A2C's and both mean returns."""
    lines = BRAX.read_text().splitlines()
    table_1 = lines.index("## Table 1: evaluation error")
    table_2 = lines.index("## Table 2: return")
    header = cells(lines[table_1 + 2])
    found: dict[str, dict[str, str]] = {}
    for line in lines[table_1 + 4 :]:
        if not line.startswith("| "):
            break
        row = dict(zip(header, cells(line), strict=True))
        ratio, estimator = groups(RATIO, row["ratio to best OPE"])
        found[row["env"]] = {
            "seeds": row["seeds"],
            "predictor": mean(row["EvA-RL predictor"]),
            "best": mean(row[estimator]),
            "estimator": estimator,
            "ratio": ratio,
        }
    for line in lines[table_2 + 4 :]:
        if not line.startswith("| "):
            break
        env, a2c, eva, normalized, _ = cells(line)
        found[env].update(a2c=mean(a2c), eva=mean(eva), normalized=normalized.split(" (")[0])
    return found


def test_reproduction_quotes_the_brax_tables():
    results = brax_measured()
    lines = (ROOT / "docs" / "reproduction.md").read_text().splitlines()
    rows = {row[0].lower(): row for row in map(cells, lines) if row and row[0].lower() in BRAX_ENVS}
    assert set(rows) == set(results), (set(rows), set(results))
    for env, m in results.items():
        _, seeds, error_ratio, _, return_ratio, *_ = rows[env]
        expected_error = f"{m['predictor']} / {m['best']} = {m['ratio']} ({m['estimator']})"
        expected_return = f"{m['normalized']} (EvA-RL {m['eva']}, A2C {m['a2c']})"
        assert (seeds, error_ratio, return_ratio) == (m["seeds"], expected_error, expected_return), env


def test_readme_quotes_the_brax_ratios():
    results = brax_measured()
    text = " ".join((ROOT / "README.md").read_text().split())
    bullet = re.search(r"\*\*Brax at 5M steps\*\*(.*?)(?: - |$)", text)
    assert bullet is not None
    errors = re.search(r"error is ([\d.]+)x, ([\d.]+)x and ([\d.]+)x the best OPE", bullet.group(1))
    returns = re.search(r"return is ([\d.]+), ([\d.]+) and ([\d.]+) of A2C's", bullet.group(1))
    assert errors is not None and returns is not None, bullet.group(1)
    assert errors.groups() == tuple(results[env]["ratio"] for env in BRAX_ENVS)
    assert returns.groups() == tuple(mean(results[env]["normalized"]) for env in BRAX_ENVS)


# Each section's per-candidate table and the gate whose verdicts it lists.
VERDICT_GATES = {
    "| candidate | J | J_hat |": "designed suite + its zoo gate, conformal",
    "| candidate | J (real) |": "real-system gate, conformal",
}


def test_each_candidates_verdict_agrees_with_its_sections_rates():
    """The verdict column (what `assess` decided for each held-out candidate) gives the false-accept
    and false-reject counts of the section's conformal row (every designed suite decides with the
    conformal interval): a column left from another rule or gate would not."""
    checked = 0
    for section in re.split(r"^## ", RESULTS.read_text(), flags=re.MULTILINE)[1:]:
        lines = section.splitlines()
        start = next((i for i, line in enumerate(lines) for head in VERDICT_GATES if line.startswith(head)), None)
        if start is None:
            continue
        gate = next(name for head, name in VERDICT_GATES.items() if lines[start].startswith(head))
        row = next(cells(line) for line in lines if line.startswith("| suite (") and f"| {gate} |" in line)
        threshold = float(groups(re.compile(r"^suite \((-?[\d.]+)\)$"), row[0])[0])
        release = float(groups(re.compile(r"J = (-?[\d.]+) ±"), section)[0])
        margin = 0.1 * abs(threshold) if threshold != 0 else 0.1 * abs(release)
        table = [cells(line) for line in lines[start + 2 :] if line.startswith("| ")]
        verdict = lines[start].strip("|").split("|").index(" verdict ")
        truths = [(float(r[1].split("±")[0]), r[verdict]) for r in table]
        accepts = sum(v == "PASS" for j, v in truths if j < threshold)
        rejects = sum(v == "FAIL" for j, v in truths if j >= threshold + margin)
        bad = sum(j < threshold for j, _ in truths)
        good = sum(j >= threshold + margin for j, _ in truths)
        assert (f"{accepts}/{bad}", f"{rejects}/{good}") == (count(row[3]), count(row[4])), lines[0]
        checked += 1
    assert checked == 9
