"""Reference-population commands: zoo build, show, remeasure."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from evagate.population.manifest import ZooManifest

from evagate.cli.common import (
    SeedOpt,
    SuiteOpt,
    gate_context,
    parse_floats,
    run_command,
    say,
    zoo_app,
)
from evagate.errors import InputError
from evagate.runtime.atomic import refuse_foreign_folder
from evagate.runtime.limits import MAX_SEED, MAX_STEPS

# What a zoo folder holds, the manifest aside, while a build is under way (killed before the first
# member was measured, it has no manifest yet).
ZOO_ENTRIES = frozenset({".lock", "policies", "measurements", "training"})


@zoo_app.command("build")
def zoo_build(
    suite: SuiteOpt,
    out: Annotated[Path, typer.Option("--out", help="zoo folder to build or resume (NAME.zoo)")],
    runs: Annotated[int, typer.Option(min=1, help="independent A2C training runs")] = 12,
    first_run_seed: Annotated[
        int, typer.Option(min=0, max=MAX_SEED, help="seed of the first training run (the others follow)")
    ] = 7000,
    steps: Annotated[int, typer.Option(min=1, max=MAX_STEPS, help="environment steps per training run")] = 2_000_000,
    stages: Annotated[int, typer.Option(min=1, help="snapshots per run, equally spaced")] = 4,
    temperatures: Annotated[str, typer.Option(help="logit temperatures of perturbed copies (comma-separated)")] = "3",
    noise: Annotated[str, typer.Option(help="parameter-noise scales of perturbed copies")] = "0.5",
    epsilons: Annotated[str, typer.Option(help="uniform-mixing weights of perturbed copies")] = "0.5",
    favour: Annotated[str, typer.Option(help="weights moved onto one favoured action")] = "0.5",
    fresh: Annotated[int, typer.Option(min=0, help="fresh random initialisations")] = 12,
    states: Annotated[int, typer.Option(min=2, help="deployment start states per member")] = 512,
    rollouts_per_state: Annotated[int, typer.Option(min=1, help="rollouts from each deployment start state")] = 2,
    uniform: Annotated[bool, typer.Option(help="include the uniform policy")] = True,
    split: Annotated[
        str,
        typer.Option(
            help="fractions of the groups (training runs, fresh networks, the uniform policy) in the fit, "
            "calibration and test splits; 0,1,0 makes a zoo of calibration policies only, which "
            "`evagate calibrate --append` adds to another zoo's"
        ),
    ] = "0.4,0.25,0.35",
    split_seed: Annotated[
        int, typer.Option(min=0, max=MAX_SEED, help="seed of the fit / calibration / test split of groups")
    ] = 0,
    seed: SeedOpt = 0,
) -> None:
    """Build (or resume) a zoo: training-run snapshots, perturbed copies, fresh initialisations and
    the uniform policy, each with its assessment behaviour and Monte Carlo J."""

    def body() -> int:
        from evagate.population.zoo import ZooRecipe, build_zoo

        refuse_foreign_folder(out, "zoo.json", ZOO_ENTRIES, "a zoo's")
        if first_run_seed + runs - 1 > MAX_SEED:
            raise InputError(f"the last run's seed would pass {MAX_SEED}", field="--first-run-seed")
        context = gate_context(suite)
        recipe = ZooRecipe(
            seeds=tuple(range(first_run_seed, first_run_seed + runs)),
            steps=steps,
            stages=stages,
            temperatures=parse_floats(temperatures, "--temperatures", above=0.0),
            noise=parse_floats(noise, "--noise", at_least=0.0),
            epsilons=parse_floats(epsilons, "--epsilons", at_least=0.0, at_most=1.0),
            favour=parse_floats(favour, "--favour", at_least=0.0, at_most=1.0),
            fresh=fresh,
            uniform=uniform,
            states=states,
            rollouts_per_state=rollouts_per_state,
            split=parse_floats(split, "--split"),
            split_seed=split_seed,
        )
        manifest = build_zoo(out, context, recipe, seed, progress=lambda message: say(message, err=True))
        echo_zoo(out, manifest)
        return 0

    run_command(body)


def echo_zoo(folder: Path, manifest: ZooManifest) -> None:
    from evagate.population.manifest import SPLITS

    counts = ", ".join(f"{len(manifest.names(split))} {split}" for split in SPLITS)
    values = [member.value for member in manifest.members.values()]
    if not values:  # a build killed before its first member was measured
        say(f"{folder}: no members measured yet for suite '{manifest.suite}'")
        return
    say(
        f"{folder}: {len(values)} members for suite '{manifest.suite}' ({counts}); "
        f"J from {min(values):.4g} to {max(values):.4g}"
    )


@zoo_app.command("show")
def zoo_show(zoo: Annotated[Path, typer.Argument(help="zoo folder (NAME.zoo)")]) -> None:
    """List a zoo's members: split, name, group and Monte Carlo J (± its standard error)."""

    def body() -> int:
        from evagate.population.manifest import read_manifest

        manifest = read_manifest(zoo)
        for name, member in sorted(manifest.members.items()):
            say(f"{member.split:<12} {name:<32} {member.group:<12} J = {member.value:.4g} ± {member.value_se:.2g}")
        echo_zoo(zoo, manifest)
        return 0

    run_command(body)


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

        refuse_foreign_folder(out, "zoo.json", ZOO_ENTRIES, "a zoo's")
        manifest = remeasure_zoo(
            zoo,
            gate_context(base),
            gate_context(suite),
            out,
            seed,
            progress=lambda message: say(message, err=True),
        )
        echo_zoo(out, manifest)
        return 0

    run_command(body)
