"""The `evagate` command line. It only parses, prints and exits: the work happens in the library,
and this is the one place where typed errors become exit codes (docs/contracts.md, 'Exit codes').

Heavy modules (JAX, orbax) are imported inside the commands that need them, so `suite validate`
and `suite schema` answer without starting JAX.
"""

from __future__ import annotations

import contextlib
import json
import sys
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from evagate.errors import EXIT_FAIL, EXIT_RUNTIME, EvagateError, InputError

app = typer.Typer(
    name="evagate",
    help="Deployment gating for RL policies with Evaluation-Aware RL (EvA-RL).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
suite_app = typer.Typer(help="Check suites, print their schema, sample start states.", no_args_is_help=True)
app.add_typer(suite_app, name="suite")
zoo_app = typer.Typer(help="Build and read reference populations of policies (zoos).", no_args_is_help=True)
app.add_typer(zoo_app, name="zoo")

_state = {"debug": False}

# Options shared by several commands (declared once).
SuiteOpt = Annotated[Path, typer.Option("--suite", "-s", help="assessment suite (YAML)")]
SeedOpt = Annotated[int, typer.Option("--seed", help="PRNG seed: same seed, same result")]
JsonOpt = Annotated[Optional[Path], typer.Option("--json", help="write the report record as JSON")]
PredictorOpt = Annotated[
    Optional[Path], typer.Option("--predictor", help="predictor bundle (default: the checkpoint's own)")
]
GatePredictorOpt = Annotated[
    Optional[Path], typer.Option("--predictor", help="the trusted predictor bundle that judges the candidate "
                                 "(default: the suite's gate.predictor; never the candidate's own)")
]
PredictorShaOpt = Annotated[
    Optional[str], typer.Option("--predictor-sha256", help="the predictor's content sha256: refuse any other bundle")
]
Checkpoint = Annotated[Path, typer.Argument(help="bundle checkpoint directory (NAME.ckpt)")]
OverwriteOpt = Annotated[bool, typer.Option(help="replace OUT if it exists")]
PoliciesOpt = Annotated[list[Path], typer.Option("--policies", help="policy bundles: --policies P1 P2 ...")]


def _load_policies(policies: list[Path], ctx: typer.Context) -> list:
    """The bundles of `--policies P1 P2 ...`: click gives an option one value, and the rest arrive as
    extra arguments (unknown options are still rejected by click, exit 2)."""
    from evagate.bundle import load_bundle

    return [load_bundle(path) for path in [*policies, *map(Path, ctx.args)]]


def _refuse_existing(out: Path, overwrite: bool) -> None:
    """Nothing the user had is overwritten unless they ask."""
    if out.exists() and not overwrite:
        raise InputError("already exists (pass --overwrite to replace it)", file=str(out))


def _check_outputs(outputs: dict[str, Optional[Path]], inputs: list[Optional[Path]]) -> None:
    """Every output path is checked before any work, so a run never writes one report and then fails
    on the next: not a folder, in a folder that exists and can be written, and not one of the inputs."""
    import os

    given = {Path(path).resolve() for path in inputs if path is not None}
    for option, path in outputs.items():
        if path is None:
            continue
        if path.resolve() in given:
            raise InputError("is one of the command's inputs; a report never replaces one", file=str(path), field=option)
        if path.is_dir():
            raise InputError("is a folder; give a file path", file=str(path), field=option)
        parent = path.absolute().parent
        if not parent.is_dir():
            raise InputError(f"folder {parent} does not exist", file=str(path), field=option)
        if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
            raise InputError("cannot be written here (permissions)", file=str(path), field=option)


def _load_suite(path: Path):
    from evagate.suite import load_suite

    return load_suite(path)


def _suite_inputs(loaded) -> list[Path]:
    """The suite file and the start-state file it names (a report must not replace either)."""
    start = loaded.suite.assessment.start_states
    return [loaded.path] + ([loaded.path.parent / start] if isinstance(start, str) else [])


def _trusted_predictor(ctx, given: Optional[Path]):
    """`--predictor`, else the suite's pinned predictor (checked against its pin), else None."""
    from evagate.bundle import load_bundle
    from evagate.gate.trust import load_predictor, suite_pin

    if given is not None:
        return load_bundle(given)
    pinned = suite_pin(ctx.loaded)
    return None if pinned is None else load_predictor(pinned)


def _console() -> Console:
    return Console(highlight=False, soft_wrap=True)


def _fail(lines: list[str], code: int) -> None:
    for line in lines:
        typer.echo(f"evagate: error: {line}", err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def _host_progress() -> Iterator[None]:
    """A progress bar on stderr for the library's host-side loops (gymnasium rollouts); it appears
    only when such a loop reports, and is gone once the command ends."""
    from evagate.runtime.progress import reporting

    state: dict = {}

    def listen(description: str, completed: int, total: int) -> None:
        if "bar" not in state:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            state["bar"] = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                                    TimeElapsedColumn(), TimeRemainingColumn(),
                                    console=Console(stderr=True), transient=True)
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


def _run(action: Callable[[], int]) -> None:
    """Run a command body; map its typed errors (and anything unexpected) to an exit code."""
    try:
        with _host_progress():
            code = action()
    except typer.Exit:
        raise
    except EvagateError as exc:
        if _state["debug"]:
            traceback.print_exc()
        problems = getattr(exc, "problems", None)
        lines = [EvagateError(m, file=exc.file, field=f).one_line() for f, m in problems] if problems else [exc.one_line()]
        _fail(lines, exc.exit_code)
    except Exception as exc:  # a bug or an environment that failed: still one line, exit 3
        if _state["debug"]:
            traceback.print_exc()
        message = " ".join(f"{type(exc).__name__}: {exc}".split())
        _fail([f"{message} (rerun with --debug for the traceback)"], EXIT_RUNTIME)
    raise typer.Exit(code)


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
    cache: Annotated[bool, typer.Option(help="persistent JAX compilation cache (repeated commands skip compiling)")] = True,
    cache_dir: Annotated[
        Optional[Path], typer.Option(help="where the cache lives (default: $EVAGATE_CACHE_DIR or ~/.cache/evagate/jax)")
    ] = None,
) -> None:
    from evagate.runtime.compile_cache import choose_cache, configure

    _state["debug"] = debug
    choice = choose_cache(cache_dir, cache)
    if choice.note:
        typer.echo(f"evagate: warning: {choice.note}", err=True)
    if choice.directory is not None:
        configure(choice)


def _context(suite, threshold: float | None = None):
    """Build a suite's environments (`suite`: its path, or the suite already loaded); `threshold`
    overrides the gate's (the suite's hashes stay those of the file, and the report shows the
    threshold that was applied)."""
    import dataclasses

    from evagate.evaluation.measure import SuiteContext
    from evagate.suite import LoadedSuite, load_suite

    loaded = suite if isinstance(suite, LoadedSuite) else load_suite(suite)
    if threshold is not None:
        gate = loaded.suite.gate.model_copy(update={"threshold": threshold})
        loaded = dataclasses.replace(loaded, suite=loaded.suite.model_copy(update={"gate": gate}))
    return SuiteContext.build(loaded)


@app.command()
def assess(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    predictor: GatePredictorOpt = None,
    predictor_sha256: PredictorShaOpt = None,
    threshold: Annotated[Optional[float], typer.Option(help="override the suite's gate threshold")] = None,
    baseline: Annotated[
        Optional[Path],
        typer.Option(help="deployed policy's bundle: FAIL if the candidate is worse than it by more than gate.baseline_margin"),
    ] = None,
    json_out: JsonOpt = None,
    junit: Annotated[Optional[Path], typer.Option("--junit", help="write a JUnit XML file (a test case per criterion)")] = None,
    markdown: Annotated[
        Optional[Path], typer.Option("--markdown", help="write a Markdown summary (also appended to $GITHUB_STEP_SUMMARY)")
    ] = None,
    seed: SeedOpt = 0,
) -> None:
    """The gate: predict the deployment value from the assessment behaviour. Exit 0 PASS, 1 FAIL."""

    def body() -> int:
        from evagate.bundle import load_bundle
        from evagate.gate.assess import assess as run_assess
        from evagate.gate.trust import choose_predictor, load_predictor
        from evagate.report.ci import write_junit, write_markdown
        from evagate.report.json_report import write_report_json
        from evagate.report.terminal import render_report
        from evagate.suite import load_suite

        loaded = load_suite(suite)
        choice = choose_predictor(loaded, predictor, predictor_sha256)
        _check_outputs({"--json": json_out, "--junit": junit, "--markdown": markdown},
                       [checkpoint, choice.path, baseline, *_suite_inputs(loaded)])
        ctx = _context(loaded, threshold)
        candidate = load_bundle(checkpoint)
        pred = load_predictor(choice)
        base = load_bundle(baseline) if baseline else None
        report = run_assess(candidate, pred, ctx, seed, baseline=base, predictor_pin=choice.pinned_by)
        render_report(report, _console())
        # Every view renders the same record; the verdict is decided before any of them is written.
        if json_out:
            write_report_json(report, json_out)
        if junit:
            write_junit(report, junit)
        write_markdown(report, markdown)
        return report.exit_code

    _run(body)


@app.command(context_settings={"allow_extra_args": True})
def calibrate(
    ctx: typer.Context,
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    policies: Annotated[
        Optional[list[Path]], typer.Option("--policies", help="held-out policy bundles: --policies P1 P2 ...")
    ] = None,
    zoo: Annotated[
        Optional[Path],
        typer.Option("--zoo", help="calibrate on this zoo's calibration members (instead of --policies)"),
    ] = None,
    rollouts_per_state: Annotated[
        int, typer.Option(min=1, help="rollouts from each deployment start state (>= 2 de-biases the squared errors)")
    ] = 2,
    episodes: Annotated[
        Optional[int],
        typer.Option(
            min=2,
            max=1_000_000,
            help="deployment start states per policy, each rolled out "
            "--rollouts-per-state times (default: the suite's query_states)",
        ),
    ] = None,
    append: Annotated[bool, typer.Option(help="keep the bundle's held-out policies and add these")] = False,
    out: Annotated[
        Optional[Path], typer.Option("--out", help="write the refreshed bundle here (default: in place)")
    ] = None,
    plot: Annotated[
        Optional[Path],
        typer.Option("--plot", help="PNG of J_hat against J (default: CHECKPOINT's name + .calibration.png)"),
    ] = None,
    transfer_from: Annotated[
        Optional[Path],
        typer.Option(
            help="the suite the predictor was fitted on, when SUITE deploys elsewhere (sim-to-real): "
            "calibrate the predictor for SUITE's deployment environment and tie it to SUITE"
        ),
    ] = None,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Refresh a predictor's calibration from fresh deployment rollouts of held-out policies."""

    def body() -> int:
        from evagate.bundle import bundle_write_lock, load_bundle, save_bundle
        from evagate.gate.calibrate import calibration_record, refreshed_metadata, zoo_calibration_record
        from evagate.gate.certify import CONFORMAL, LEMMA, ZOO, Calibration
        from evagate.report.plot import calibration_plot
        from evagate.suite import load_suite

        context = _context(suite)
        source = load_suite(transfer_from) if transfer_from else None
        target = out or checkpoint
        if out is not None:
            _refuse_existing(out, overwrite)
        if (zoo is None) == (not policies and not ctx.args):
            raise InputError("give either --policies or --zoo", field="--policies")
        # Locked from the read to the write: a second calibrate of the same bundle is refused, so
        # neither one's record is lost.
        with bundle_write_lock(target):
            predictor = load_bundle(checkpoint)
            if zoo is not None:
                if transfer_from is not None:
                    raise InputError(
                        "a zoo was measured on its own suite; it cannot calibrate a transfer", field="--zoo"
                    )
                entries = zoo_calibration_record(predictor, zoo, context)
                metadata = refreshed_metadata(
                    predictor, entries, context, seed, append, provenance=ZOO, source=zoo.name
                )
            else:
                bundles = _load_policies(policies or [], ctx)
                entries = calibration_record(
                    predictor,
                    bundles,
                    context,
                    seed,
                    episodes,
                    transfer_from=source,
                    rollouts_per_state=rollouts_per_state,
                )
                metadata = refreshed_metadata(predictor, entries, context, seed, append, transfer_from=source)
            # Atomic: the path holds the old bundle or the refreshed one at every instant.
            save_bundle(
                target,
                metadata,
                policy_params=predictor.policy_params,
                predictor_params=predictor.predictor_params,
                overwrite=True,
            )
        all_entries = metadata.calibration["policies"]
        gate = context.loaded.suite.gate
        record = Calibration.from_metadata(metadata.calibration, str(target))
        half_widths = record.half_widths(gate.confidence, gate.zeta_bound)
        png = plot or target.with_name(target.name.removesuffix(".ckpt") + ".calibration.png")
        calibration_plot(
            all_entries,
            half_widths,
            gate.threshold,
            png,
            f"{context.loaded.suite.name}: {len(all_entries)} calibration policies",
        )
        count = f"{len(all_entries)} {record.provenance} polic{'y' if len(all_entries) == 1 else 'ies'}"
        typer.echo(
            f"calibrated {target} on {count}: mean |J - J_hat| "
            f"{record.abs_errors.mean():.4g}, zeta_hat {half_widths[LEMMA]:.4g} ({gate.zeta_bound}), conformal "
            f"half-width {half_widths[CONFORMAL]:.4g} at confidence {gate.confidence:g}"
        )
        typer.echo(f"wrote {target} and {png}")
        return 0

    _run(body)


def _parse_betas(text: str) -> tuple[float, ...]:
    """`--beta 0.01` or a sweep `--beta 0,0.01,0.1` -> the distinct values, in the order given."""
    try:
        values = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise InputError(f"'{text}' is not a number or a comma-separated list of numbers", field="--beta") from None
    if not values or any(not (v >= 0) for v in values):  # also refuses NaN
        raise InputError(f"'{text}': each beta must be a number >= 0", field="--beta")
    if len(set(values)) != len(values):
        raise InputError(f"'{text}' repeats a value", field="--beta")
    return values


@app.command()
def train(
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="run directory: checkpoint, metrics, curves, bundles")],
    beta: Annotated[
        str,
        typer.Option(
            help="predictability coefficient (paper: 0, 0.01, 0.1; 0 is standard RL), or a "
            "comma-separated sweep, e.g. 0,0.01,0.1: one vmapped job, a bundle per cell"
        ),
    ] = "0.01",
    steps: Annotated[int, typer.Option(min=1, help="environment steps per seed")] = 10_000_000,
    seeds: Annotated[int, typer.Option(min=1, help="seeds trained together (vmapped)")] = 1,
    predictor: Annotated[
        str, typer.Option(help="co-learn, or frozen:BUNDLE (pre-trained and kept fixed)")
    ] = "co-learn",
    lr: Annotated[
        Optional[float],
        typer.Option(
            help="policy learning rate (default: MinAtar 5e-3, benchmarks/results/minatar-lr.md; "
            "Brax 3e-3, benchmarks/results/brax.md)"
        ),
    ] = None,
    envs: Annotated[
        Optional[int],
        typer.Option(
            min=1, help="parallel environments (default: MinAtar 64, Brax 256; the paper's Brax runs used 2048)"
        ),
    ] = None,
    population_copies: Annotated[
        int,
        typer.Option(
            min=0,
            help="population co-learning: perturbed copies of the policy "
            "(or of older snapshots) whose behaviour and returns the "
            "predictor also fits, per round; 0 is off (the paper's "
            "Algorithm 1)",
        ),
    ] = 0,
    population_every: Annotated[int, typer.Option(min=1, help="updates between rounds of copies")] = 5,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="updates between checkpoints")] = 50,
    resume: Annotated[bool, typer.Option(help="continue the run in OUT from its checkpoint")] = False,
    devices: Annotated[
        Optional[int],
        typer.Option(min=1, help="shard the seeds over this many devices (default: all that divide --seeds)"),
    ] = None,
    coordinator: Annotated[
        Optional[str], typer.Option(help="multi-host: ADDR:PORT of process 0's coordinator, or auto (Slurm, MPI, TPU)")
    ] = None,
    num_processes: Annotated[Optional[int], typer.Option(min=1, help="multi-host: processes in the run")] = None,
    process_id: Annotated[
        Optional[int], typer.Option(min=0, help="multi-host: this process's index (0 writes)")
    ] = None,
    seed: SeedOpt = 0,
) -> None:
    """Train predictor-policy pairs with EvA-RL (A2C + predictability penalty + co-learned predictor)."""

    def body() -> int:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        from evagate.train.driver import TrainSpec, config_for_suite, predictor_never_started, run_training
        from evagate.train.sharding import initialize, is_writer

        # Before anything computes: JAX joins the cluster first or not at all.
        initialize(coordinator, num_processes, process_id)
        if predictor != "co-learn" and not predictor.startswith("frozen:"):
            raise InputError(f"--predictor must be co-learn or frozen:BUNDLE, not '{predictor}'")
        frozen = Path(predictor.removeprefix("frozen:")) if predictor.startswith("frozen:") else None
        betas = _parse_betas(beta)
        ctx = _context(suite)
        overrides = dict(total_timesteps=steps, beta=max(betas), co_learn=frozen is None)
        if lr is not None:
            overrides["lr"] = lr
        if envs is not None:
            overrides["num_envs"] = envs
        if population_copies:
            if frozen is not None:
                raise InputError(
                    "--population-copies feeds a co-learned predictor; a frozen one learns nothing from it",
                    field="--population-copies",
                )
            overrides.update(population_copies=population_copies, population_every=population_every)
        spec = TrainSpec(
            config=config_for_suite(ctx, **overrides),
            seed=seed,
            num_seeds=seeds,
            checkpoint_every=checkpoint_every,
            frozen_predictor=frozen,
            betas=betas if len(betas) > 1 else (),
        )
        runs = len(spec.cells)
        console = _console() if is_writer() else Console(quiet=True)  # one progress bar per run, not per process
        columns = [
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} updates"),
            TextColumn("{task.fields[rate]}"),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        ]
        with Progress(*columns, console=console, transient=False) as bar:
            task = bar.add_task("train", total=spec.config.num_updates, rate="", stats="")
            import time as _time

            # The rate counts from the first chunk's end, so it excludes compilation and resumed updates.
            first: dict[str, float] = {}

            def progress(done: int, total: int, rows: list) -> None:
                first.setdefault("updates", done)
                first.setdefault("time", _time.perf_counter())
                # Episodes finished in the last 20 updates: with 1000-step Brax episodes most
                # updates finish none, and a staggered start finishes none for 1000 steps per env.
                recent = [r for r in rows[-runs * 20 :] if r["episodes"] > 0]
                finished = sum(r["episodes"] for r in recent)
                ret = sum(r["episodic_return"] * r["episodes"] for r in recent) / finished if finished else None
                mae = sum(r["predictor_mae"] for r in recent) / len(recent) if recent else None
                elapsed = _time.perf_counter() - first["time"]
                steps_done = (done - first["updates"]) * spec.config.num_envs * spec.config.num_steps * runs
                rate = f"{steps_done / elapsed:,.0f} steps/s" if elapsed > 0 and steps_done else ""
                stats = (
                    f"return {ret:.2f}  predictor MAE {mae:.3f}"
                    if finished
                    else "return -  (no episode has finished yet)"
                )
                bar.update(task, completed=done, rate=rate, stats=stats)

            bundles = run_training(spec, ctx, out, resume=resume, on_progress=progress, devices=devices)
        if is_writer():
            for path in bundles:
                typer.echo(f"wrote {path}")
            for line in predictor_never_started(out, spec):
                typer.echo(f"warning: {line}", err=True)
            if spec.betas:
                typer.echo(f"wrote {out / 'summary.md'}")
        return 0

    _run(body)


@app.command()
def verify(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    episodes: Annotated[
        int, typer.Option(min=1, max=1_000_000, help="Monte Carlo episodes in the deployment env")
    ] = 1000,
    predictor: PredictorOpt = None,
    json_out: JsonOpt = None,
    seed: SeedOpt = 0,
    fail_on_miss: Annotated[
        bool,
        typer.Option(
            "--fail-on-miss",
            help="exit 1 when the interval misses the Monte Carlo J (a scheduled spot-check of the gate)",
        ),
    ] = False,
) -> None:
    """Ground truth by Monte Carlo in the deployment environment, beside the prediction."""

    def body() -> int:
        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import own_predictor
        from evagate.gate.assess import verify as run_verify
        from evagate.report.json_report import write_report_json
        from evagate.report.terminal import render_verify

        loaded = _load_suite(suite)
        _check_outputs({"--json": json_out}, [checkpoint, predictor, *_suite_inputs(loaded)])
        ctx = _context(loaded)
        candidate = load_bundle(checkpoint)
        pred = _trusted_predictor(ctx, predictor)
        if pred is None and fail_on_miss:
            # A spot-check of the gate checks the gate's predictor, never the candidate's own.
            raise InputError(
                "has no trusted interval to check: give --predictor or pin gate.predictor in the suite",
                file=str(checkpoint),
                field="--fail-on-miss",
            )
        pred = pred or own_predictor(candidate, ctx)
        report = run_verify(candidate, ctx, episodes, seed, pred)
        render_verify(report, _console())
        if json_out:
            write_report_json(report, json_out)
        if fail_on_miss and report.covered is False:
            _console().print("[bold red]MISS[/bold red]: the interval does not cover the Monte Carlo J (exit 1)")
            return EXIT_FAIL
        return 0

    _run(body)


@app.command(context_settings={"allow_extra_args": True})
def fit(
    ctx: typer.Context,
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="predictor bundle to write (NAME.ckpt)")],
    policies: Annotated[
        Optional[list[Path]], typer.Option("--policies", help="policy bundles: --policies P1 P2 ...")
    ] = None,
    zoo: Annotated[
        Optional[Path], typer.Option("--zoo", help="fit on this zoo's fit members (instead of --policies)")
    ] = None,
    kind: Annotated[
        str,
        typer.Option(
            help="with --zoo: neighbours (the nearest fitted policies' mean J), linear (Eq. 51, ridge) or transformer "
            "(appendix B)"
        ),
    ] = "neighbours",
    fingerprint: Annotated[
        bool,
        typer.Option(
            help="with --zoo and the linear kind: also read the policy's action distribution at the assessment start "
            "states (white-box)"
        ),
    ] = True,
    steps: Annotated[int, typer.Option(min=1, help="with --kind transformer: Adam steps")] = 3000,
    intercept: Annotated[bool, typer.Option(help="fit an intercept b (Eq. 51); off: minimum-norm w only")] = False,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Fit a linear predictor on existing policies: assessment behaviour -> deployment values."""

    def body() -> int:
        from evagate.bundle import save_bundle
        from evagate.evaluation.fit import (
            fit_linear_predictor,
            fit_zoo_neighbours,
            fit_zoo_predictor,
            fit_zoo_transformer,
        )

        context = _context(suite)
        _refuse_existing(out, overwrite)
        if (zoo is None) == (not policies and not ctx.args):
            raise InputError("give either --policies or --zoo", field="--policies")
        if zoo is not None:
            from evagate.population.zoo import check_zoo_fits, member_names, member_record, read_manifest

            manifest = read_manifest(zoo)
            check_zoo_fits(manifest, context, zoo)
            names = member_names(manifest, "fit")
            if len(names) < 2:
                raise InputError(
                    f"has {len(names)} fit members; a fit needs at least 2", file=str(zoo), field="members"
                )
            records = [member_record(zoo, manifest, name) for name in names]
            groups = [manifest["members"][name]["group"] for name in names]
            if kind == "neighbours":
                metadata, params = fit_zoo_neighbours(records, groups, context, fingerprint, zoo.name)
            elif kind == "linear":
                metadata, params = fit_zoo_predictor(records, groups, context, fingerprint, zoo.name)
            elif kind == "transformer":
                metadata, params = fit_zoo_transformer(records, context, seed, steps, source=zoo.name)
            else:
                raise InputError(f"'{kind}' is not a predictor kind (neighbours, linear, transformer)", field="--kind")
            count = len(records)
        else:
            bundles = _load_policies(policies or [], ctx)
            metadata, params = fit_linear_predictor(bundles, context, seed, intercept)
            count = len(bundles)
        save_bundle(out, metadata, predictor_params=params, overwrite=overwrite)
        if metadata.predictor.kind == "transformer":
            typer.echo(
                f"fitted a transformer predictor on {count} policies: final training MSE "
                f"{metadata.training['final_loss']:.4g}"
            )
        elif metadata.predictor.kind == "neighbours":
            typer.echo(
                f"fitted a neighbours predictor on {count} policies: {metadata.predictor.config['neighbours']} "
                f"neighbours (cross-validated squared error {min(metadata.training['cv_mse'].values()):.4g})"
            )
        else:
            w = ", ".join(f"{x:.6g}" for x in params["w"])
            extra = f" and {len(params['v'])} fingerprint weights" if "v" in params else ""
            typer.echo(f"fitted a linear predictor on {count} policies: w = ({w}){extra}, b = {float(params['b']):.6g}")
        typer.echo(f"wrote {out}")
        return 0

    _run(body)


@app.command("log")
def log_behaviour(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="logged-data .npz to write (format: README, 'Logged data')")],
    episodes: Annotated[int, typer.Option(min=1, max=1_000_000, help="trajectories to log from mu_D")] = 100,
    epsilon: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="mix uniform actions into the policy: "
            "pi_b = (1 - eps) pi + eps / A (continuous: "
            "eps times the uniform density on [-1, 1]^A)",
        ),
    ] = 0.0,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Record behaviour data for OPE: the checkpoint's policy in the deployment environment."""

    def body() -> int:
        import jax

        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import check_policy_runs_in, require_jittable
        from evagate.ope.collect import log_behaviour as collect
        from evagate.ope.data import save_logged

        _refuse_existing(out, overwrite)
        ctx = _context(suite)
        require_jittable(ctx.deployment, "evagate log", str(suite), "deployment.env")
        bundle = load_bundle(checkpoint)
        check_policy_runs_in(bundle, ctx.deployment)
        data = collect(
            ctx.deployment,
            bundle.policy,
            bundle.policy_params,
            jax.random.PRNGKey(seed),
            episodes,
            ctx.loaded.suite.deployment.horizon,
            epsilon,
        )
        save_logged(out, data)
        typer.echo(f"wrote {data.trajectories} trajectories ({data.steps} steps) of {data.env} to {out}")
        return 0

    _run(body)


@app.command()
def ope(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    data: Annotated[Path, typer.Option("--data", help="logged behaviour data (.npz, from evagate log)")],
    estimators: Annotated[
        str, typer.Option(help="comma-separated: fqe, tis, wis, pdis, wpdis, dr, wdr")
    ] = "fqe,tis,pdis,dr",
    resamples: Annotated[int, typer.Option(min=2, help="bootstrap resamples for TIS/WIS/PDIS/WPDIS")] = 1000,
    model_resamples: Annotated[int, typer.Option(min=2, help="bootstrap refits of FQE (serving FQE, DR, WDR)")] = 20,
    json_out: JsonOpt = None,
    seed: SeedOpt = 0,
) -> None:
    """Off-policy estimates of the checkpoint's J from logged data, each with a bootstrap interval."""

    def body() -> int:
        from evagate.bundle import load_bundle
        from evagate.ope.data import load_logged
        from evagate.ope.evaluate import ope_report, parse_estimators
        from evagate.report.json_report import write_report_json
        from evagate.report.terminal import render_ope

        names = parse_estimators(estimators)
        loaded = _load_suite(suite)
        _check_outputs({"--json": json_out}, [checkpoint, data, *_suite_inputs(loaded)])
        ctx = _context(loaded)
        candidate = load_bundle(checkpoint)
        logged = load_logged(data)
        report = ope_report(candidate, ctx, logged, str(data), names, seed, resamples, model_resamples)
        render_ope(report, _console())
        if json_out:
            write_report_json(report, json_out)
        return 0

    _run(body)


@app.command()
def compare(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    data: Annotated[Optional[Path], typer.Option("--data", help="logged behaviour data for OPE (.npz)")] = None,
    estimators: Annotated[str, typer.Option(help="OPE estimators, comma-separated")] = "fqe,tis,pdis,dr",
    episodes: Annotated[
        int, typer.Option(min=0, max=1_000_000, help="Monte Carlo episodes for the truth (0: skip)")
    ] = 1000,
    predictor: PredictorOpt = None,
    resamples: Annotated[int, typer.Option(min=2, help="bootstrap resamples for TIS/WIS/PDIS/WPDIS")] = 1000,
    model_resamples: Annotated[int, typer.Option(min=2, help="bootstrap refits of FQE (serving FQE, DR, WDR)")] = 20,
    json_out: JsonOpt = None,
    seed: SeedOpt = 0,
) -> None:
    """The predictor's J beside OPE estimates and the Monte Carlo truth, for one candidate."""

    def body() -> int:
        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import own_predictor
        from evagate.gate.compare import compare as run_compare
        from evagate.ope.data import load_logged
        from evagate.ope.evaluate import parse_estimators
        from evagate.report.json_report import write_report_json
        from evagate.report.terminal import render_compare

        names = parse_estimators(estimators) if data else ()
        loaded = _load_suite(suite)
        _check_outputs({"--json": json_out}, [checkpoint, predictor, data, *_suite_inputs(loaded)])
        ctx = _context(loaded)
        candidate = load_bundle(checkpoint)
        pred = _trusted_predictor(ctx, predictor) or own_predictor(candidate, ctx)
        logged = load_logged(data) if data else None
        if pred is None and logged is None:
            raise InputError(
                "nothing to compare: no predictor (give --predictor or pin gate.predictor in the suite) and no --data",
                file=str(checkpoint),
            )
        report = run_compare(
            candidate,
            ctx,
            predictor=pred,
            data=logged,
            data_path=str(data) if data else None,
            estimators=names,
            episodes=episodes,
            seed=seed,
            resamples=resamples,
            model_resamples=model_resamples,
        )
        render_compare(report, _console())
        if json_out:
            write_report_json(report, json_out)
        return 0

    _run(body)


@app.command()
def inspect(
    checkpoint: Checkpoint,
    sha256: Annotated[bool, typer.Option("--sha256", help="print only the content sha256 (what a pin names)")] = False,
) -> None:
    """What a bundle holds: env, networks, training, calibration, hashes (as JSON)."""

    def body() -> int:
        from evagate.bundle import load_bundle

        bundle = load_bundle(checkpoint)
        if sha256:
            typer.echo(bundle.sha256)
            return 0
        typer.echo(json.dumps(bundle.metadata.model_dump(mode="json"), indent=2))
        return 0

    _run(body)


@suite_app.command("validate")
def suite_validate(
    path: Annotated[Path, typer.Argument(help="suite YAML")],
    schema_only: Annotated[
        bool, typer.Option(help="check schema and files only, not the start states against the environments")
    ] = False,
) -> None:
    """Check a suite: schema, start-state file, environments and start states. Exit 0 valid, 2 invalid."""

    def body() -> int:
        from evagate.suite import load_suite

        loaded = load_suite(path)
        if not schema_only:
            from evagate.envs.validate import validate_without_jax

            # Without starting JAX: gymnax and gridworld from recorded specs, gymnasium from its
            # host-side adapter; anything else builds the suite's context.
            if not validate_without_jax(loaded):
                from evagate.evaluation.measure import SuiteContext

                SuiteContext.build(loaded)
        typer.echo(
            f"{path}: valid suite '{loaded.suite.name}' with {loaded.num_start_states} start states; "
            f"sha256 {loaded.sha256}"
        )
        return 0

    _run(body)


@suite_app.command("sample")
def suite_sample(
    env: Annotated[str, typer.Option("--env", help="environment id to sample states in")],
    base: Annotated[
        Optional[Path],
        typer.Option("--from", help="bundle of the base policy that is rolled out (default: uniform random actions)"),
    ] = None,
    k: Annotated[int, typer.Option("--k", min=1, help="number of start states")] = 5,
    out: Annotated[Path, typer.Option("--out", help=".npz file to write (name it NAME.states.npz)")] = Path(
        "states.npz"
    ),
    episodes: Annotated[int, typer.Option(min=1, help="rollouts of the base policy")] = 16,
    steps: Annotated[int, typer.Option(min=1, help="steps per rollout")] = 100,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Draw assessment start-states from a base policy's rollouts (section 4) into an .npz."""

    def body() -> int:
        import io

        import jax
        import numpy as np

        from evagate.bundle import load_bundle
        from evagate.envs.gymnasium_env import is_host_side
        from evagate.envs.host_rollout import sample_states
        from evagate.envs.registry import make_env
        from evagate.evaluation.measure import check_policy_runs_in
        from evagate.evaluation.sample import sample_start_states
        from evagate.nets.policy import uniform_policy_for
        from evagate.runtime.atomic import write_bytes_atomic

        _refuse_existing(out, overwrite)
        adapter = make_env(env)
        if base is None:
            policy, policy_params = uniform_policy_for(adapter.action_space), {}
        else:
            bundle = load_bundle(base)
            check_policy_runs_in(bundle, adapter)
            policy, policy_params = bundle.policy, bundle.policy_params
        sample = sample_states if is_host_side(adapter) else sample_start_states
        states = sample(adapter, policy, policy_params, jax.random.PRNGKey(seed), k, episodes, steps)
        buffer = io.BytesIO()
        np.savez(buffer, **adapter.state_arrays(states))
        write_bytes_atomic(out, buffer.getvalue())
        typer.echo(f"wrote {k} start states of {env} to {out}")
        return 0

    _run(body)


@suite_app.command("schema")
def suite_schema() -> None:
    """Print the suite JSON Schema (for editor completion)."""

    def body() -> int:
        from evagate.suite import suite_json_schema

        typer.echo(json.dumps(suite_json_schema(), indent=2))
        return 0

    _run(body)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("evagate: interrupted", err=True)
        sys.exit(EXIT_RUNTIME)


def _floats(text: str, field: str) -> tuple[float, ...]:
    try:
        return tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise InputError(f"'{text}' is not a comma-separated list of numbers", field=field) from None


@zoo_app.command("build")
def zoo_build(
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="zoo folder to build or resume (NAME.zoo)")],
    runs: Annotated[int, typer.Option(min=1, help="independent A2C training runs")] = 12,
    first_run_seed: Annotated[int, typer.Option(help="seed of the first training run (the others follow)")] = 7000,
    steps: Annotated[int, typer.Option(min=1, help="environment steps per training run")] = 2_000_000,
    stages: Annotated[int, typer.Option(min=1, help="snapshots per run, equally spaced")] = 4,
    temperatures: Annotated[str, typer.Option(help="logit temperatures of perturbed copies (comma-separated)")] = "3",
    noise: Annotated[str, typer.Option(help="parameter-noise scales of perturbed copies")] = "0.5",
    epsilons: Annotated[str, typer.Option(help="uniform-mixing weights of perturbed copies")] = "0.5",
    favour: Annotated[str, typer.Option(help="weights moved onto one favoured action")] = "0.5",
    fresh: Annotated[int, typer.Option(min=0, help="fresh random initialisations")] = 12,
    states: Annotated[int, typer.Option(min=2, help="deployment start states per member")] = 512,
    rollouts_per_state: Annotated[int, typer.Option(min=1, help="rollouts from each deployment start state")] = 2,
    split_seed: Annotated[int, typer.Option(help="seed of the fit / calibration / test split of groups")] = 0,
    seed: SeedOpt = 0,
) -> None:
    """Build (or resume) a zoo: training-run snapshots, perturbed copies, fresh initialisations and
    the uniform policy, each with its assessment behaviour and Monte Carlo J."""

    def body() -> int:
        from evagate.population.zoo import ZooRecipe, build_zoo

        context = _context(suite)
        recipe = ZooRecipe(
            seeds=tuple(range(first_run_seed, first_run_seed + runs)),
            steps=steps,
            stages=stages,
            temperatures=_floats(temperatures, "--temperatures"),
            noise=_floats(noise, "--noise"),
            epsilons=_floats(epsilons, "--epsilons"),
            favour=_floats(favour, "--favour"),
            fresh=fresh,
            states=states,
            rollouts_per_state=rollouts_per_state,
            split_seed=split_seed,
        )
        manifest = build_zoo(out, context, recipe, seed, progress=lambda message: typer.echo(message, err=True))
        _echo_zoo(out, manifest)
        return 0

    _run(body)


def _echo_zoo(folder: Path, manifest: dict) -> None:
    from evagate.population.zoo import SPLITS, member_names

    counts = ", ".join(f"{len(member_names(manifest, split))} {split}" for split in SPLITS)
    values = [member["value"] for member in manifest["members"].values()]
    typer.echo(
        f"{folder}: {len(values)} members for suite '{manifest['suite']}' ({counts}); "
        f"J from {min(values):.4g} to {max(values):.4g}"
    )


@zoo_app.command("show")
def zoo_show(zoo: Annotated[Path, typer.Argument(help="zoo folder (NAME.zoo)")]) -> None:
    """List a zoo's members: split, group, origin and Monte Carlo J."""

    def body() -> int:
        from evagate.population.zoo import read_manifest

        manifest = read_manifest(zoo)
        for name, member in sorted(manifest["members"].items()):
            typer.echo(f"{member['split']:<12} {name:<32} J = {member['value']:.4g} ± {member['value_se']:.2g}")
        _echo_zoo(zoo, manifest)
        return 0

    _run(body)


@zoo_app.command("remeasure")
def zoo_remeasure(
    zoo: Annotated[Path, typer.Argument(help="zoo folder to copy (NAME.zoo)")],
    base: Annotated[Path, typer.Option("--base-suite", help="the suite the zoo was measured on")],
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="zoo folder to write")],
    seed: SeedOpt = 0,
) -> None:
    """Measure a zoo's members again for another suite that differs only in its assessment (a
    designed suite): assessment behaviour anew, deployment samples and splits kept."""

    def body() -> int:
        from evagate.population.zoo import remeasure_zoo

        manifest = remeasure_zoo(
            zoo, _context(base), _context(suite), out, seed, progress=lambda message: typer.echo(message, err=True)
        )
        _echo_zoo(out, manifest)
        return 0

    _run(body)


@suite_app.command("design")
def suite_design(
    suite: SuiteOpt,
    zoo: Annotated[Path, typer.Option("--zoo", help="zoo measured on SUITE (its fit split is used)")],
    out: Annotated[Path, typer.Option("--out", help="designed suite to write (NAME.yaml; NAME.states.npz beside it)")],
    budgets: Annotated[
        str, typer.Option(help="environment steps per assessment (k x M x H_A), comma-separated")
    ] = "50,200,800,3200",
    horizons: Annotated[str, typer.Option(help="assessment horizons H_A to try")] = "10,30,100",
    rollouts: Annotated[str, typer.Option(help="rollouts per state M to try")] = "1,4",
    pool: Annotated[
        int, typer.Option(min=2, help="candidate start states (half from the zoo's best fit policy, half uniform)")
    ] = 24,
    max_states: Annotated[int, typer.Option(min=1, help="at most this many start states k")] = 8,
    choose: Annotated[
        Optional[int], typer.Option(help="the budget whose design is written (default: the largest)")
    ] = None,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Choose start states, H_A and M that minimise the cross-validated error of J_hat across a zoo,
    per budget; write the chosen design as a suite and a PNG of error against budget."""

    def body() -> int:
        import io

        import numpy as np
        import yaml

        from evagate.population.design import design
        from evagate.report.plot import design_plot
        from evagate.runtime.atomic import write_bytes_atomic, write_text_atomic

        context = _context(suite)
        _refuse_existing(out, overwrite)
        budget_list = tuple(int(b) for b in _floats(budgets, "--budgets"))
        result = design(
            context,
            zoo,
            budget_list,
            tuple(int(h) for h in _floats(horizons, "--horizons")),
            tuple(int(m) for m in _floats(rollouts, "--rollouts")),
            pool,
            max_states,
            seed=seed,
            progress=lambda message: typer.echo(message, err=True),
        )
        if not result.by_budget:
            raise InputError(
                "no design fits these budgets (a budget must allow at least one state of the shortest horizon)",
                field="--budgets",
            )
        budget = choose if choose is not None else max(result.by_budget)
        if budget not in result.by_budget:
            raise InputError(f"is not one of the designed budgets {sorted(result.by_budget)}", field="--choose")
        chosen = result.by_budget[budget]
        name = out.name.removesuffix(".yaml")
        states_name = f"{name}.states.npz"
        import jax

        picked = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[list(chosen.states)], result.pool_states)
        buffer = io.BytesIO()
        np.savez(buffer, **context.assessment.state_arrays(picked))
        write_bytes_atomic(out.with_name(states_name), buffer.getvalue())
        data = yaml.safe_load(suite.read_text())
        data["name"] = name
        data["assessment"].update(start_states=states_name, horizon=chosen.horizon, rollouts_per_state=chosen.rollouts)
        data["gate"].pop("predictor", None)  # the base suite's predictor does not fit the designed protocol
        header = (
            f"# Designed by `evagate suite design --suite {suite} --zoo {zoo} --budgets {budgets} --horizons "
            f"{horizons} --rollouts {rollouts} --pool {pool} --max-states {max_states} --seed {seed}`: "
            f"{len(chosen.states)} states, H_A {chosen.horizon}, M {chosen.rollouts} "
            f"({chosen.steps} steps per assessment); cross-validated RMSE of J_hat {chosen.cv_rmse:.4g} "
            f"over the zoo's fit split (no assessment: {result.baseline_rmse:.4g}).\n"
        )
        write_text_atomic(out, header + yaml.safe_dump(data, sort_keys=False))
        png = out.with_name(f"{name}.design.png")
        design_plot(result, png, f"{name}: design over the zoo's fit split")
        for b, d in sorted(result.by_budget.items()):
            typer.echo(
                f"budget {b}: k {len(d.states)}, H_A {d.horizon}, M {d.rollouts} ({d.steps} steps), "
                f"cross-validated RMSE {d.cv_rmse:.4g}"
            )
        typer.echo(f"wrote {out}, {out.with_name(states_name)} and {png}")
        return 0

    _run(body)
