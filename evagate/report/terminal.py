"""Rich terminal views of the report records."""

from __future__ import annotations

import math
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from evagate.report.format import number as _num
from evagate.report.format import plural
from evagate.report.record import PIN_TEXT, BatchReport, CompareReport, Estimate, OPEReport, Report, VerifyReport


def _estimate_rows(table: Table, estimate: Estimate, chosen_label: str) -> None:
    """`chosen_label` marks the suite's interval (`gate.interval`): what it does in this view."""
    table.add_row("J_hat", _num(estimate.j_hat))
    table.add_row(
        "calibration",
        escape(
            f"{estimate.calibration_policies} policies: {estimate.provenance_text or estimate.method} ({estimate.provenance})"
            + ("" if estimate.independent_queries else "; J_hat on the deployment sample's own states")
        ),
    )
    table.add_row(
        "zeta (Lemma 3.2)",
        escape(
            f"{_num(estimate.zeta)}  [{estimate.zeta_bound} bound at level {estimate.zeta_level:g}"
            + (", de-biased squared errors" if estimate.debiased else "")
            + "".join(
                f"; {kind} {_num(value)}" for kind, value in estimate.zeta_bounds.items() if kind != estimate.zeta_bound
            )
            + "]"
        ),
    )
    if estimate.query_states > 1:
        table.add_row(
            "query sampling",
            escape(
                f"± {_num(estimate.query_margin)}  [level {estimate.query_level:g}, "
                f"standard error {_num(estimate.query_se)} of the mean over "
                f"{estimate.query_states} query states]"
            ),
        )
    for kind, info in (("lemma-3.2", estimate.lemma), ("conformal", estimate.conformal)):
        if info is None:
            continue
        chosen = f"  ({chosen_label})" if kind == estimate.interval else ""
        table.add_row(
            f"{kind} interval", escape(f"[{_num(info.lower)}, {_num(info.upper)}]  ± {_num(info.half_width)}{chosen}")
        )
    if estimate.lemma is None:
        table.add_row("interval", escape(f"[{_num(estimate.lower)}, {_num(estimate.upper)}]"))


def render_report(report: Report, console: Console) -> None:
    returns = Table(
        title=f"assessment: {report.assessment.env}, horizon {report.assessment.horizon}, "
        f"M = {report.assessment.rollouts_per_state}"
    )
    for column in ("state", "mean return", "std"):
        returns.add_column(column, justify="right")
    for row in report.assessment.returns:
        returns.add_row(str(row.state), _num(row.mean), _num(row.std))
    console.print(returns)

    summary = Table(show_header=False, title=escape(f"gate: {report.suite.name}"))
    summary.add_column("field", style="bold")
    summary.add_column("value")
    summary.add_row("checkpoint", escape(f"{report.checkpoint.path}  ({report.checkpoint.sha256[:12]})"))
    summary.add_row(
        "predictor",
        escape(f"{report.predictor.path}  ({report.predictor.sha256[:12]}), {PIN_TEXT[report.predictor_pin]}"),
    )
    summary.add_row(
        "suite", escape(f"{report.suite.path}  ({report.suite.sha256[:12]}), seed {report.provenance.seed}")
    )
    point_rule = report.gate.rule == "point"
    _estimate_rows(
        summary, report.estimate, "the suite's; the point rule does not apply it" if point_rule else "decides"
    )
    summary.add_row(
        "rule", f"{report.gate.rule}, threshold {report.gate.threshold:.10g}, {report.gate.interval} interval"
    )
    if report.gate.baseline is not None:
        base = report.gate.baseline
        summary.add_row(
            "baseline",
            escape(
                f"{base.path}  ({base.sha256[:12]}): J_hat {_num(base.j_hat)}, margin {report.gate.baseline_margin:g}"
            ),
        )
    novelty = report.in_distribution
    summary.add_row(
        "in distribution",
        escape(
            f"{'yes' if novelty.ok else 'no'}: p = {_num(novelty.p_value)} (refused at <= {_num(novelty.level)}; "
            f"{novelty.features}, nearest-neighbour score {_num(novelty.score)})"
        ),
    )
    console.print(summary)
    shown = set()
    for criterion in report.criteria:
        mark = "[green]pass[/green]" if criterion.passed else "[red]FAIL[/red]"
        console.print(f"  {mark} {criterion.name}: {escape(criterion.message)}", highlight=False)
        shown.add(criterion.message)
    for reason in report.reasons:
        if reason not in shown:
            console.print(f"  - {escape(reason)}", highlight=False)
    for note in report.notes:
        console.print(f"  note: {escape(note)}", highlight=False)
    style = "bold green" if report.verdict == "PASS" else "bold red"
    console.print(f"[{style}]{report.verdict}[/{style}] (exit {report.exit_code})")


def render_verify(report: VerifyReport, console: Console) -> None:
    table = Table(show_header=False, title=escape(f"verify: {report.suite.name}"))
    table.add_column("field", style="bold")
    table.add_column("value")
    table.add_row("checkpoint", escape(f"{report.checkpoint.path}  ({report.checkpoint.sha256[:12]})"))
    table.add_row(
        "J (Monte Carlo)", f"{_num(report.j_mc)} ± {_num(report.j_mc_se)} (standard error, {report.episodes} episodes)"
    )
    if report.estimate is not None:
        _estimate_rows(table, report.estimate, "the suite's: 'covers J' checks it")
        table.add_row(
            "interval covers J",
            escape(
                str(report.covered) + "".join(f"  [{kind}: {covered}]" for kind, covered in report.covered_by.items())
            ),
        )
    console.print(table)


def render_ope(report: OPEReport, console: Console) -> None:
    table = Table(
        title=escape(
            f"off-policy evaluation: {report.suite.name}, {report.trajectories} logged trajectories "
            f"({report.steps} steps), horizon {report.horizon}, gamma {report.gamma:g}"
        )
    )
    for column in ("estimator", "J estimate", f"{report.confidence:.0%} percentile", "basic", "resamples"):
        table.add_column(column, justify="right")
    for row in report.estimates:
        if not math.isfinite(row.estimate):  # a self-normalized estimator whose weights all vanish
            table.add_row(row.estimator.upper(), "undefined", "no logged trajectory has weight > 0", "-", "-")
            continue
        drawn = str(row.resamples) + (f" ({row.undefined_resamples} undefined)" if row.undefined_resamples else "")
        basic = (
            "-"
            if row.basic_low is None or row.basic_high is None
            else f"[{_num(row.basic_low)}, {_num(row.basic_high)}]"
        )
        table.add_row(row.estimator.upper(), _num(row.estimate), f"[{_num(row.low)}, {_num(row.high)}]", basic, drawn)
    console.print(table)
    console.print(
        escape(
            f"checkpoint {report.checkpoint.path} ({report.checkpoint.sha256[:12]}), data {report.data.path} "
            f"({report.data.sha256[:12]}); importance-weight effective sample size "
            f"{_num(report.effective_sample_size)} of {report.trajectories}"
        ),
        highlight=False,
    )
    if report.fqe is not None:
        fqe = report.fqe
        state = "converged" if fqe.converged else "did not converge (the estimate still moved more than the tolerance)"
        refits = f"; {fqe.refits_converged} of {fqe.refits} bootstrap refits converged" if fqe.refits else ""
        console.print(escape(f"FQE: {fqe.backups} Bellman backups, {state}{refits}"), highlight=False)
    for warning in report.warnings:
        console.print(f"[yellow]warning[/yellow]: {escape(warning)}", highlight=False)


def render_compare(report: CompareReport, console: Console) -> None:
    """One row per method, narrow enough for an 80-column CI log; what each interval is follows the table."""
    truth = ""
    if report.j_mc is not None:
        assert report.j_mc_se is not None  # measured together with j_mc
        truth = f"J (Monte Carlo) = {_num(report.j_mc)} ± {_num(report.j_mc_se)} over {report.episodes} episodes"
    table = Table(
        title=escape(f"compare: {report.suite.name}, {Path(report.checkpoint.path).name}"), caption=truth or None
    )
    table.add_column("method", no_wrap=True)
    for column in ("J estimate", "interval") + (("|error|", "covers J") if report.j_mc is not None else ()):
        table.add_column(column, justify="right", no_wrap=True)
    kinds = []
    for row in report.rows:
        method = row.method if row.method.startswith("predictor") else row.method.upper()
        if not math.isfinite(row.estimate):
            table.add_row(method, "undefined", "-", *(["-", "-"] if report.j_mc is not None else []))
            kinds.append(f"{method}: undefined, no logged trajectory has weight > 0")
            continue
        cells = [method, _num(row.estimate), f"[{_num(row.low)}, {_num(row.high)}]"]
        if report.j_mc is not None:
            assert row.abs_error is not None  # every row has one when the truth was measured
            cells += [_num(row.abs_error), "yes" if row.covered else "no"]
        table.add_row(*cells)
        kinds.append(f"{method}: {row.interval}")
    console.print(table)
    for line in kinds:
        console.print(f"  {escape(line)}", highlight=False)
    for warning in report.warnings:
        console.print(f"[yellow]warning[/yellow]: {escape(warning)}", highlight=False)


def render_batch(batch: BatchReport, console: Console) -> None:
    """The candidates' summary: one row each, in ranking order (or the order given)."""
    order = "ranked by the interval's lower end" if batch.ranked else "in the order given"
    table = Table(
        title=escape(f"gate: {batch.reports[0].suite.name}, {plural(len(batch.reports), 'candidate')}, {order}")
    )
    table.add_column("#", justify="right")
    table.add_column("candidate")
    table.add_column("verdict")
    table.add_column("J_hat", justify="right")
    table.add_column("interval", justify="right")
    table.add_column("failed")
    for row in batch.candidates:
        colour = "green" if row.verdict == "PASS" else "red"
        table.add_row(
            str(row.position),
            escape(f"{Path(row.checkpoint.path).name.removesuffix('.ckpt')} {row.checkpoint.sha256[:8]}"),
            f"[{colour}]{row.verdict}[/{colour}]",
            _num(row.j_hat),
            f"[{_num(row.lower)}, {_num(row.upper)}]",
            escape(", ".join(row.failed)) or "-",
        )
    console.print(table)
    for row, report in zip(batch.candidates, batch.reports, strict=True):  # why each one failed
        for criterion in report.criteria:
            if not criterion.passed:
                name = Path(row.checkpoint.path).name.removesuffix(".ckpt")
                console.print(escape(f"  {name}: fail {criterion.name}: {criterion.message}"), highlight=False)
    first = batch.reports[0]
    console.print(
        escape(
            f"predictor {first.predictor.path} ({first.predictor.sha256[:12]}), {PIN_TEXT[first.predictor_pin]}; "
            f"suite {first.suite.path} ({first.suite.sha256[:12]}); seed {batch.provenance.seed} for every candidate"
        ),
        highlight=False,
    )
    if batch.ranked:
        best = batch.best
        verdict = f"ships: {best.checkpoint.path}" if best is not None else "no candidate passes"
    else:
        verdict = "every candidate passes" if batch.passed else "not every candidate passes"
    style = "bold green" if batch.passed else "bold red"
    console.print(f"[{style}]{batch.verdict}[/{style}] (exit {batch.exit_code}): {escape(verdict)}")
