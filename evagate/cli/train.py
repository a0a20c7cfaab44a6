"""The train command: EvA-RL runs with a progress bar, resumable."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from evagate.cli.common import (
    SeedOpt,
    SuiteOpt,
    app,
    gate_context,
    new_console,
    run_command,
    say,
)
from evagate.errors import InputError
from evagate.runtime.atomic import refuse_foreign_folder
from evagate.runtime.limits import MAX_STEPS


def parse_betas(text: str) -> tuple[float, ...]:
    """`--beta 0.01` or a sweep `--beta 0,0.01,0.1` -> the values, in the order given (checked by
    `evagate.api.training_spec`)."""
    if any(not part.strip() for part in text.split(",")):
        raise InputError(f"'{text}' has an empty entry", field="--beta")
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"'{text}' is not a number or a comma-separated list of numbers", field="--beta") from None


@app.command()
def train(
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="run directory: checkpoint, metrics, curves, bundles")],
    steps: Annotated[
        int,
        typer.Option(
            min=1,
            max=MAX_STEPS,
            help="environment steps per seed (required): the paper trains 10M on MinAtar (about 25k steps/s on 2 CPU "
            "cores) and 20M on Brax; the README's tutorial, 1M",
            show_default=False,
        ),
    ],
    beta: Annotated[
        str,
        typer.Option(
            help="predictability coefficient (paper: 0, 0.01, 0.1; 0 is standard RL), or a "
            "comma-separated sweep, e.g. 0,0.01,0.1: one vmapped job, a bundle per cell"
        ),
    ] = "0.01",
    seeds: Annotated[int, typer.Option(min=1, help="seeds trained together (vmapped)")] = 1,
    predictor: Annotated[
        str, typer.Option(help="co-learn, or frozen:BUNDLE (pre-trained and kept fixed)")
    ] = "co-learn",
    lr: Annotated[
        Optional[float],
        typer.Option(help="policy learning rate (default: MinAtar 5e-3, the best of a sweep of A2C rates; Brax 3e-3)"),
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
    population_every: Annotated[
        Optional[int], typer.Option(min=1, help="updates between rounds of copies (default 5)")
    ] = None,
    predictor_layers: Annotated[
        Optional[int],
        typer.Option(min=1, help="transformer layers of the co-learned predictor (default 4, appendix D)"),
    ] = None,
    predictor_every: Annotated[
        int,
        typer.Option(
            min=1,
            help="fit the co-learned predictor on every n-th update only (1: every update, Algorithm 1; "
            "faster for one seed, and changes the algorithm: benchmarks/results/predictor-every.md)",
        ),
    ] = 1,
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
        if lr is not None and not 0 < lr < math.inf:  # before JAX starts; NaN too (TrainConfig checks float32)
            raise InputError(f"{lr:g} must be above 0 and finite", field="--lr")
        if population_every is not None and not population_copies:
            raise InputError(
                "sets the rounds of population copies: it needs --population-copies", field="--population-every"
            )
        if predictor == "frozen:":
            raise InputError("frozen: needs the pre-trained predictor's bundle, frozen:BUNDLE", field="--predictor")
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        from evagate.api import training_spec
        from evagate.train.driver import CHECKPOINT, check_device_count, predictor_never_started, run_training

        refuse_foreign_folder(out, CHECKPOINT, frozenset(), "a training run's")
        from evagate.train.sharding import initialize, is_writer

        # Before anything computes: JAX joins the cluster first or not at all.
        initialize(coordinator, num_processes, process_id)
        if devices is not None:
            check_device_count(devices)  # before the suite's environments are built
        if predictor != "co-learn" and not predictor.startswith("frozen:"):
            raise InputError(f"--predictor must be co-learn or frozen:BUNDLE, not '{predictor}'")
        ctx = gate_context(suite)
        config: dict = {}
        if lr is not None:
            config["lr"] = lr
        if envs is not None:
            config["num_envs"] = envs
        if population_copies:
            config["population_copies"] = population_copies
            if population_every is not None:
                config["population_every"] = population_every
        if predictor_layers is not None:
            config["predictor_layers"] = predictor_layers
        if predictor_every != 1:
            config["predictor_every"] = predictor_every
        spec = training_spec(
            ctx,
            beta=parse_betas(beta),
            steps=steps,
            seeds=seeds,
            seed=seed,
            frozen_predictor=predictor.removeprefix("frozen:") if predictor.startswith("frozen:") else None,
            checkpoint_every=checkpoint_every,
            **config,
        )
        runs = len(spec.cells)
        per_update = spec.config.num_envs * spec.config.num_steps
        if spec.config.num_updates * per_update != steps:  # training runs whole updates
            say(
                f"note: training {spec.config.num_updates:,} updates of {spec.config.num_envs} x "
                f"{spec.config.num_steps} = {spec.config.num_updates * per_update:,} steps per seed "
                f"(--steps {steps:,} in whole updates)",
                err=True,
            )
        console = new_console() if is_writer() else Console(quiet=True)  # one progress bar per run, not per process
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
                say(f"wrote {path}")
            for line in predictor_never_started(out, spec):
                typer.echo(f"warning: {line}", err=True)
            if spec.betas:
                say(f"wrote {out / 'summary.md'}")
        return 0

    run_command(body)
