"""Report commands: the records' JSON Schema, and a ledger's history. Neither starts JAX."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from evagate.cli.common import report_app, run_command
from evagate.cli.paths import require_existing
from evagate.errors import InputError


@report_app.command("schema")
def schema(
    kind: Annotated[
        Optional[str],
        typer.Option(help="one record kind (assess, assess-batch, verify, ope, compare, error); default: any"),
    ] = None,
) -> None:
    """Print the JSON Schema of the records `--json` writes (+-inf and NaN are the strings
    "Infinity", "-Infinity", "NaN")."""

    def body() -> int:
        from evagate.report.record import RECORD_KINDS
        from evagate.report.schema import record_schema

        if kind is not None and kind not in RECORD_KINDS:
            raise InputError(f"'{kind}' is not a record kind ({', '.join(RECORD_KINDS)})", field="--kind")
        typer.echo(json.dumps(record_schema(kind), indent=2))
        return 0

    run_command(body)


@report_app.command("history")
def history(
    ledger: Annotated[Path, typer.Argument(help="a JSON-lines ledger written by assess --history")],
    plot: Annotated[
        Optional[Path], typer.Option("--plot", help="PNG of J_hat and its interval across the ledger's runs")
    ] = None,
) -> None:
    """The gate runs of a ledger, oldest first: date, candidate, verdict, J_hat and interval."""

    def body() -> int:
        require_existing({"LEDGER": ledger})
        from rich.markup import escape
        from rich.table import Table

        from evagate.cli.common import new_console
        from evagate.cli.paths import check_output_paths
        from evagate.report.format import number, plural
        from evagate.report.history import history_plot, read_ledger

        check_output_paths({"--plot": plot}, [ledger])
        entries = read_ledger(ledger)
        if not entries:
            raise InputError("holds no gate run", file=str(ledger))
        runs = len({entry.line for entry in entries})
        counted = f"{plural(runs, 'gate run')}, {plural(len(entries), 'candidate')} gated"
        table = Table(title=escape(f"{ledger}: {counted}"))
        for column in ("line", "written (UTC)", "candidate", "verdict", "J_hat", "interval"):
            table.add_column(column, justify="right" if column in ("line", "J_hat", "interval") else "left")
        for entry in entries:
            est, report = entry.report.estimate, entry.report
            table.add_row(
                str(entry.line),
                entry.created[:16].replace("T", " "),
                escape(f"{Path(report.checkpoint.path).name.removesuffix('.ckpt')} {report.checkpoint.sha256[:8]}"),
                report.verdict,
                number(est.j_hat),
                f"[{number(est.lower)}, {number(est.upper)}]",
            )
        console = new_console()
        console.print(table)
        if plot is not None:
            suites = sorted({entry.report.suite.name for entry in entries})
            history_plot(entries, plot, f"gate history: {', '.join(suites)} ({counted})")
            console.print(f"wrote {escape(str(plot))}")
        return 0

    run_command(body)
