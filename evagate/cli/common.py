"""What every command shares: the typer apps, shared options, and the one place where typed errors
become exit codes (docs/contracts.md, "Exit codes")."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from evagate.cli.paths import to_stdout
from evagate.cli.usage import OneLineUsageErrors
from evagate.errors import EXIT_RUNTIME, EvagateError, InputError, RuntimeFailure
from evagate.runtime.limits import MAX_SEED

app = typer.Typer(
    name="evagate",
    cls=OneLineUsageErrors,
    help="Deployment gating for RL policies with Evaluation-Aware RL (EvA-RL).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,  # --install-completion, --show-completion
)


suite_app = typer.Typer(help="Check suites, print their schema, sample start states.", no_args_is_help=True)


app.add_typer(suite_app, name="suite")


zoo_app = typer.Typer(help="Build and read reference populations of policies (zoos).", no_args_is_help=True)


app.add_typer(zoo_app, name="zoo")


import_app = typer.Typer(
    help="Make a policy bundle from a network trained elsewhere (ONNX, safetensors).", no_args_is_help=True
)


app.add_typer(import_app, name="import")


report_app = typer.Typer(help="Read gate records: their JSON Schema, a ledger's history.", no_args_is_help=True)


app.add_typer(report_app, name="report")


cli_state = {"debug": False, "quiet": False, "verbose": False}


def say(text: str, err: bool = False) -> None:
    """An informational line ("wrote ...", a summary, progress). `--quiet` silences it; errors,
    warnings and what a command was asked to output (JSON, a hash, a schema) are never silenced."""
    if not cli_state["quiet"]:
        typer.echo(text, err=err)


# Options shared by several commands (declared once).
SuiteOpt = Annotated[Path, typer.Option("--suite", "-s", help="assessment suite (YAML)")]


SeedOpt = Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="PRNG seed: same seed, same result")]


JsonOpt = Annotated[
    Optional[Path], typer.Option("--json", help="write the report record as JSON ('-': to stdout, the table to stderr)")
]


REPORT_FOLDER_SUMMARY = "summary.md"  # the batch summary in a --report-dir folder


def report_console(*outputs: Optional[Path]) -> Console:
    """Where the human-readable report goes: stdout, or stderr when a machine-readable one is
    written to stdout (`--json -`), so that a pipe receives the JSON alone."""
    return Console(
        highlight=False, soft_wrap=True, stderr=any(to_stdout(path) for path in outputs), quiet=cli_state["quiet"]
    )


def write_output(text: str, path: Path) -> None:
    """One view of a report (JSON, JUnit XML) to `path`, atomically, or to stdout for '-'."""
    from evagate.runtime.atomic import write_text_atomic

    if to_stdout(path):
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        write_text_atomic(path, text)


def write_summary(text: str, markdown: Optional[Path], step_summary: Optional[Path]) -> None:
    """A Markdown summary to `--markdown` (a file, or stdout for '-') and appended to the step
    summary, when either is given."""
    from evagate.report.ci import write_markdown

    if markdown is not None and to_stdout(markdown):
        write_output(text, markdown)
        markdown = None
    write_markdown(text, markdown, step_summary)


PredictorOpt = Annotated[
    Optional[Path],
    typer.Option(
        "--predictor", help="predictor bundle (default: the suite's pinned predictor, else the checkpoint's own)"
    ),
]


GatePredictorOpt = Annotated[
    Optional[Path],
    typer.Option(
        "--predictor",
        help="the trusted predictor bundle that judges the candidate "
        "(default: the suite's gate.predictor; never the candidate's own)",
    ),
]


PredictorShaOpt = Annotated[
    Optional[str], typer.Option("--predictor-sha256", help="the predictor's content sha256: refuse any other bundle")
]


Checkpoint = Annotated[Path, typer.Argument(help="bundle checkpoint directory (NAME.ckpt)")]


Candidates = Annotated[
    list[Path], typer.Argument(help="candidate bundle(s) (NAME.ckpt); several are gated in one run", show_default=False)
]


OverwriteOpt = Annotated[bool, typer.Option(help="replace OUT if it exists")]


PoliciesOpt = Annotated[list[Path], typer.Option("--policies", help="policy bundles: --policies P1 P2 ...")]


def load_policy_bundles(policies: list[Path], ctx: typer.Context) -> list:
    """The bundles of `--policies P1 P2 ...`: click gives an option one value, and the rest arrive as
    extra arguments (unknown options are still rejected by click, exit 2)."""
    from evagate.bundle import load_bundle

    return [load_bundle(path) for path in [*policies, *map(Path, ctx.args)]]


def load_suite_file(path: Path):
    from evagate.suite import load_suite

    return load_suite(path)


def suite_file_inputs(path: Path) -> list[Path]:
    """The suite at `path` and the start-state file it names (loaded without JAX; a bad suite is
    bad input here as anywhere)."""
    return suite_input_paths(load_suite_file(path))


def suite_input_paths(loaded) -> list[Path]:
    """The suite file and the start-state file it names (a report must not replace either)."""
    start = loaded.suite.assessment.start_states
    return [loaded.path] + ([loaded.path.parent / start] if isinstance(start, str) else [])


def trusted_predictor_choice(ctx, given: Optional[Path], given_sha256: Optional[str] = None):
    """(bundle, who pinned it) for `--predictor` (held to the suite's pin and `--predictor-sha256`,
    as `assess` holds it), else the suite's pinned predictor, else None."""
    from evagate.gate.trust import load_predictor, optional_predictor

    choice = optional_predictor(ctx.loaded, given, given_sha256)
    return None if choice is None else (load_predictor(choice), choice.pinned_by)


def new_console() -> Console:
    """Where a command's human-readable tables go (silent under --quiet)."""
    return Console(highlight=False, soft_wrap=True, quiet=cli_state["quiet"])


def exit_with(lines: list[str], code: int) -> None:
    for line in lines:
        typer.echo(f"evagate: error: {line}", err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def host_progress() -> Iterator[None]:
    """A progress bar on stderr for the library's host-side loops (gymnasium rollouts); it appears
    only when such a loop reports, and is gone once the command ends."""
    from evagate.runtime.progress import reporting

    state: dict = {}

    def listen(description: str, completed: int, total: int) -> None:
        if "bar" not in state:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            state["bar"] = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.percentage:>3.0f}%"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True, quiet=cli_state["quiet"]),
                transient=True,
            )
            state["bar"].start()
            state["tasks"] = {}
        bar, tasks = state["bar"], state["tasks"]
        if description not in tasks:
            tasks[description] = bar.add_task(description, total=total)
        bar.update(tasks[description], completed=completed, total=total)

    try:
        with reporting(listen):
            yield
    finally:
        if "bar" in state:
            state["bar"].stop()


@dataclasses.dataclass
class ErrorOutputs:
    """Where a command writes an error record if it stops with exit 2 or 3, so that CI still has a
    record and no view is left holding the last run's verdict: the `ErrorRecord` as JSON, an
    errored JUnit test case, an error summary as Markdown (also appended to the step summary), and
    a report folder holding only that summary. Armed by the command once its output paths have
    been checked, so an error record never lands on a path that was refused."""

    command: str
    json: Optional[Path] = None
    junit: Optional[Path] = None
    markdown: Optional[Path] = None
    report_dir: Optional[Path] = None
    step_summary: Optional[Path] = None
    seed: int = 0
    armed: bool = False

    def arm(self, step_summary: Optional[Path] = None) -> None:
        self.armed = True
        self.step_summary = step_summary

    def write(self, lines: list[str], code: int) -> None:
        if not self.armed:
            return
        from evagate.report.ci import error_junit_xml, error_markdown
        from evagate.report.record import ErrorRecord, provenance
        from evagate.runtime.atomic import rewrite_folder

        record = ErrorRecord(command=self.command, exit_code=code, errors=lines, provenance=provenance(self.seed))
        views: list[tuple[Optional[Path], Callable[[], str]]] = [
            (self.json, record.to_json),
            (self.junit, lambda: error_junit_xml(record)),
        ]
        for path, render in views:
            if path is not None:
                self._attempt(path, lambda: write_output(render(), path))
        summary = error_markdown(record)
        self._attempt(
            self.markdown or self.step_summary, lambda: write_summary(summary, self.markdown, self.step_summary)
        )
        if self.report_dir is not None:
            folder = self.report_dir
            self._attempt(folder, lambda: rewrite_folder(folder, {REPORT_FOLDER_SUMMARY: summary.encode()}))

    @staticmethod
    def _attempt(path: Optional[Path], write: Callable[[], None]) -> None:
        try:
            write()
        except (OSError, RuntimeFailure) as exc:  # the error itself is what matters: say so, and go on
            typer.echo(f"evagate: warning: could not write the error record to {path}: {exc}", err=True)


MAX_UNEXPECTED_CHARS = 300  # an unexpected error's one line, before the pointer to --debug


def error_lines(exc: EvagateError) -> list[str]:
    """The one-line messages of an error: one per invalid field where validation named several."""
    problems = getattr(exc, "problems", None)
    return [EvagateError(m, file=exc.file, field=f).one_line() for f, m in problems] if problems else [exc.one_line()]


def run_command(action: Callable[[], int], outputs: Optional[ErrorOutputs] = None) -> None:
    """Run a command body; map its typed errors (and anything unexpected) to an exit code, writing
    an error record to the command's armed report paths."""
    started = time.perf_counter()
    try:
        with host_progress():
            code = action()
        if cli_state["verbose"]:
            typer.echo(f"evagate: done in {time.perf_counter() - started:.2f} s (exit {code})", err=True)
    except typer.Exit:
        raise
    except KeyboardInterrupt:  # Ctrl-C: a runtime failure, and CI gets a record saying so
        if outputs is not None:
            outputs.write(["interrupted"], EXIT_RUNTIME)
        exit_with(["interrupted"], EXIT_RUNTIME)
    except EvagateError as exc:
        if cli_state["debug"]:
            traceback.print_exc()
        lines = error_lines(exc)
        if outputs is not None:
            outputs.write(lines, exc.exit_code)
        exit_with(lines, exc.exit_code)
    except Exception as exc:  # a bug or an environment that failed: still one line, exit 3
        if cli_state["debug"]:
            traceback.print_exc()
        message = " ".join(f"{type(exc).__name__}: {exc}".split())
        if len(message) > MAX_UNEXPECTED_CHARS:  # its text may come from a candidate's graph or a library's traceback
            message = message[: MAX_UNEXPECTED_CHARS - 3] + "..."
        lines = [f"{message} (rerun with --debug for the traceback)"]
        if outputs is not None:
            outputs.write(lines, EXIT_RUNTIME)
        exit_with(lines, EXIT_RUNTIME)
    raise typer.Exit(code)


def _print_version(value: bool) -> None:
    if value:
        from evagate.version import __version__  # the one version source (pyproject reads it too)

        typer.echo(f"evagate {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_print_version, is_eager=True, help="print the version and exit")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
    quiet: Annotated[
        bool,
        typer.Option(
            "--quiet", "-q", help="print only errors, warnings and what was asked for (--json -, --sha256, a schema)"
        ),
    ] = False,
    verbose: Annotated[
        bool,
        typer.Option("--verbose", "-v", help="also say which compilation cache is used and how long the command took"),
    ] = False,
    cache: Annotated[
        bool, typer.Option(help="persistent JAX compilation cache (repeated commands skip compiling)")
    ] = True,
    cache_dir: Annotated[
        Optional[str],  # text, so that an empty value is told apart from "." (it means the default, as the variable's)
        typer.Option(help="where the cache lives (default: $EVAGATE_CACHE_DIR or ~/.cache/evagate/jax)"),
    ] = None,
) -> None:
    from evagate.runtime.compile_cache import choose_cache, configure

    cli_state.update(debug=debug, quiet=quiet, verbose=verbose and not quiet)
    choice = choose_cache(Path(cache_dir) if cache_dir else None, cache)
    if choice.note:
        typer.echo(f"evagate: warning: {choice.note}", err=True)
    if choice.directory is not None:
        configure(choice)
    if cli_state["verbose"]:
        typer.echo(f"evagate: compilation cache {choice.directory or 'off'}", err=True)


def gate_context(suite, threshold: float | None = None):
    """A suite's environments (`evagate.api.suite_context`)."""
    from evagate.api import suite_context

    return suite_context(suite, threshold)


class _OutputToClosedPipe:
    """stdout that goes quiet once its reader is gone (`evagate assess ... | head -1`): the command
    finishes and exits with its own code, where a write to the closed pipe would end it with another
    (a PASS exited 1)."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def _discard(self) -> None:

        with contextlib.suppress(OSError, ValueError):  # later writes, and the final flush, go nowhere
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._discard()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._discard()

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # as Ctrl-C: the same exit 3, error record and clean-up


def main() -> None:
    sys.stdout = _OutputToClosedPipe(sys.stdout)
    # A CI runner cancels or times a job out with SIGTERM: stop as on Ctrl-C (exit 3, with the
    # error record), not with the signal's own status, which no exit-code contract lists.
    signal.signal(signal.SIGTERM, _terminated)
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("evagate: interrupted", err=True)
        sys.exit(EXIT_RUNTIME)


def parse_floats(
    text: str, field: str, at_least: float | None = None, above: float | None = None, at_most: float | None = None
) -> tuple[float, ...]:
    """A comma-separated list of finite numbers, each within the given bounds: checked here, before
    any work, so a value out of range is bad input rather than a failure after training."""
    import math

    try:
        values = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise InputError(f"'{text}' is not a comma-separated list of numbers", field=field) from None
    for value in values:
        if not math.isfinite(value):
            raise InputError(f"{value} is not a finite number", field=field)
        if at_least is not None and value < at_least:
            raise InputError(f"{value:g} is below {at_least:g}", field=field)
        if above is not None and value <= above:
            raise InputError(f"{value:g} must be above {above:g}", field=field)
        if at_most is not None and value > at_most:
            raise InputError(f"{value:g} is above {at_most:g}", field=field)
    return values
