"""CI views of a gate report: JUnit XML (one test case per gate criterion, which CI systems show
natively) and a Markdown summary (GitHub's `$GITHUB_STEP_SUMMARY`). Both render the one record."""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

from evagate.report.format import number as _num
from evagate.report.format import plural
from evagate.report.record import PIN_TEXT, BatchReport, ErrorRecord, Report
from evagate.runtime.atomic import write_text_atomic

STEP_SUMMARY = "GITHUB_STEP_SUMMARY"


def junit_xml(report: Report | BatchReport) -> str:
    """`<testsuites>` with one `<testsuite name="evagate: SUITE">` per candidate and one `<testcase>`
    per criterion; a failed criterion carries a `<failure>` whose message is the criterion's reason."""
    reports = report.reports if isinstance(report, BatchReport) else [report]
    failures = sum(not c.passed for r in reports for c in r.criteria)
    root = ET.Element(
        "testsuites",
        name="evagate",
        tests=str(sum(len(r.criteria) for r in reports)),
        failures=str(failures),
        time=f"{sum(r.timings.total_s for r in reports):.3f}",
    )
    for one in reports:
        _junit_suite(root, one, batch=len(reports) > 1)
    return _xml_document(root)


def _junit_suite(root: ET.Element, report: Report, batch: bool) -> None:
    failures = sum(not criterion.passed for criterion in report.criteria)
    name = f"evagate: {report.suite.name}" + (f": {report.checkpoint.path}" if batch else "")
    suite = ET.SubElement(
        root,
        "testsuite",
        name=_xml(name),
        tests=str(len(report.criteria)),
        failures=str(failures),
        errors="0",
        time=f"{report.timings.total_s:.3f}",
        timestamp=report.provenance.created,
    )
    properties = ET.SubElement(suite, "properties")
    for key, value in (
        ("verdict", report.verdict),
        ("checkpoint", report.checkpoint.path),
        ("checkpoint.sha256", report.checkpoint.sha256),
        ("predictor", report.predictor.path),
        ("predictor.sha256", report.predictor.sha256),
        ("predictor.pinned_by", report.predictor_pin),
        ("suite", report.suite.path),
        ("suite.sha256", report.suite.sha256),
        ("j_hat", _num(report.estimate.j_hat)),
        ("lower", _num(report.estimate.lower)),
        ("upper", _num(report.estimate.upper)),
        ("interval", report.estimate.interval),
        ("seed", str(report.provenance.seed)),
        ("evagate", report.provenance.evagate),
        ("jax", report.provenance.jax),
    ):
        ET.SubElement(properties, "property", name=key, value=_xml(value))
    classname = _xml(f"evagate.{report.suite.name}")
    for criterion in report.criteria:
        case = ET.SubElement(suite, "testcase", classname=classname, name=_xml(criterion.name), time="0")
        if not criterion.passed:
            failure = ET.SubElement(case, "failure", message=_xml(criterion.message), type="GateCriterionFailed")
            failure.text = _xml(criterion.message)
        else:
            ET.SubElement(case, "system-out").text = _xml(criterion.message)


def error_junit_xml(record: ErrorRecord) -> str:
    """A command that stopped (exit 2 or 3): one test case that errored, with the message."""
    root = ET.Element("testsuites", name="evagate", tests="1", failures="0", errors="1", time="0")
    suite = ET.SubElement(
        root,
        "testsuite",
        name=_xml(f"evagate {record.command}"),
        tests="1",
        failures="0",
        errors="1",
        time="0",
        timestamp=record.provenance.created,
    )
    case = ET.SubElement(suite, "testcase", classname="evagate", name=_xml(record.command), time="0")
    message = "; ".join(record.errors)
    error = ET.SubElement(case, "error", message=_xml(message), type=f"exit {record.exit_code}")
    error.text = _xml(message)
    return _xml_document(root)


def _xml_document(root: ET.Element) -> str:
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# Characters that can open Markdown or HTML markup anywhere in a line (line-start-only markers
# like "-" or "1." cannot take effect: every user string is put mid-line, on one line).
_MARKUP = re.compile(r"([\\`*_\[\]<>|#~!])")
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def _text(text: object) -> str:
    """A string from the report (suite names, paths, messages) as inert Markdown: on one line, with
    every markup character backslash-escaped and `&` as an entity, so it cannot add a heading, a
    code span, a table cell, a link or an HTML comment."""
    flat = " ".join(_CONTROL.sub(" ", str(text)).split())
    return _MARKUP.sub(r"\\\1", flat.replace("&", "&amp;"))


def _xml(text: object) -> str:
    """A string for XML: ElementTree escapes markup, but characters XML 1.0 forbids must go."""
    return _CONTROL.sub(" ", str(text))


def markdown_summary(report: Report) -> str:
    est = report.estimate
    icon = "✅" if report.verdict == "PASS" else "❌"
    # The verdict comes first, before any string the report carries.
    lines = [
        f"### {icon} {report.verdict} (exit {report.exit_code}): evagate gate {_text(report.suite.name)}",
        "",
        f"Candidate {_text(report.checkpoint.path)} ({report.checkpoint.sha256[:12]}), predictor "
        f"{_text(report.predictor.path)} ({report.predictor.sha256[:12]}, {PIN_TEXT[report.predictor_pin]}), suite "
        f"{_text(report.suite.path)} ({report.suite.sha256[:12]}), seed {report.provenance.seed}, "
        f"evagate {_text(report.provenance.evagate)}.",
        "",
        "| criterion | result | detail |",
        "| --- | --- | --- |",
    ]
    lines += [
        f"| {_text(c.name)} | {'pass' if c.passed else '**FAIL**'} | {_text(c.message)} |" for c in report.criteria
    ]
    lines += [
        "",
        "| estimate | value |",
        "| --- | --- |",
        f"| J_hat | {_num(est.j_hat)} |",
    ]
    for kind, info in (("lemma-3.2", est.lemma), ("conformal", est.conformal)):
        if info is not None:
            chosen = " (decides)" if kind == est.interval else ""
            lines.append(f"| {kind} interval{chosen} | [{_num(info.lower)}, {_num(info.upper)}] |")
    lines += [
        f"| zeta_hat | {_num(est.zeta)} ({est.zeta_bound} bound at level {est.zeta_level:g}, "
        f"{est.calibration_policies} calibration policies, confidence {est.confidence:g}) |",
        f"| rule | {report.gate.rule}, threshold {report.gate.threshold:.10g} |",
        f"| in distribution | {'yes' if report.in_distribution.ok else 'no'} (p = {_num(report.in_distribution.p_value)}, "
        f"refused at <= {_num(report.in_distribution.level)}) |",
        f"| calibration | {report.estimate.calibration_policies} policies, {report.estimate.provenance} |",
        "",
    ]
    return "\n".join(lines) + "\n"


def batch_markdown(batch: BatchReport) -> str:
    """The batch's summary table, then each candidate's summary."""
    icon = "✅" if batch.passed else "❌"
    order = "ranked by the interval's lower end" if batch.ranked else "in the order given"
    lines = [
        f"### {icon} {batch.verdict} (exit {batch.exit_code}): evagate gate, {plural(len(batch.reports), 'candidate')}, {order}",
        "",
        "| # | candidate | verdict | J_hat | interval | failed |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {row.position} | {_text(row.checkpoint.path)} | {row.verdict} | {_num(row.j_hat)} | "
        f"[{_num(row.lower)}, {_num(row.upper)}] | {_text(', '.join(row.failed)) or '-'} |"
        for row in batch.candidates
    ]
    return "\n".join(lines) + "\n\n" + "".join(markdown_summary(report) for report in batch.reports)


def markdown_text(report: Report | BatchReport) -> str:
    """The Markdown summary of one report or of a batch."""
    return batch_markdown(report) if isinstance(report, BatchReport) else markdown_summary(report)


def error_markdown(record: ErrorRecord) -> str:
    """A command that stopped (exit 2 or 3): the summary says so, with the messages."""
    lines = [f"### ⚠️ ERROR (exit {record.exit_code}): evagate {_text(record.command)}", ""]
    lines += [f"- {_text(line)}" for line in record.errors]
    return "\n".join(lines) + "\n"


def step_summary_path() -> Path | None:
    """GitHub's `$GITHUB_STEP_SUMMARY`, the file a step's Markdown is appended to, when it is set."""
    summary = os.environ.get(STEP_SUMMARY)
    return Path(summary) if summary else None


def write_markdown(text: str, path: str | Path | None, step_summary: Path | None) -> None:
    """Write a summary to `path` (if given) and append it to `step_summary` (if given)."""
    if path is not None:
        write_text_atomic(path, text)
    if step_summary is not None:
        # GitHub gives each step its own file and reads it after the step: appending is the protocol.
        with open(step_summary, "a", encoding="utf-8") as handle:
            handle.write(text)
