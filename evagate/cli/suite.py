"""Suite commands: validate, schema, sample, design."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from evagate.cli.common import (
    OverwriteOpt,
    SeedOpt,
    SuiteOpt,
    error_lines,
    gate_context,
    parse_floats,
    run_command,
    say,
    suite_app,
    suite_input_paths,
)
from evagate.cli.paths import check_new_outputs, check_output_paths
from evagate.errors import EXIT_BAD_INPUT, InputError
from evagate.runtime.atomic import refuse_existing
from evagate.runtime.limits import MAX_START_STATES


@suite_app.command("validate")
def suite_validate(
    paths: Annotated[list[Path], typer.Argument(help="suite YAML file(s)", show_default=False)],
    schema_only: Annotated[
        bool, typer.Option(help="check schema and files only, not the start states against the environments")
    ] = False,
) -> None:
    """Check suites: schema, start-state file, environments and start states. Exit 0 all valid, 2 any invalid."""

    def check(path: Path) -> str:
        from evagate.gate.trust import suite_pin
        from evagate.suite import load_suite

        loaded = load_suite(path)
        suite_pin(loaded)  # a pinned predictor must be where the suite says
        if not schema_only:
            from evagate.envs.validate import validate_without_jax

            # Without starting JAX: gymnax and gridworld from recorded specs, gymnasium from its
            # host-side adapter; anything else builds the suite's context.
            if not validate_without_jax(loaded):
                from evagate.evaluation.measure import SuiteContext

                SuiteContext.build(loaded)
        return f"{path}: valid suite '{loaded.suite.name}' with {loaded.num_start_states} start states; sha256 {loaded.sha256}"

    def body() -> int:
        if len(paths) == 1:  # one suite: its error is the command's (exit 2, or 3 for an environment that fails)
            say(check(paths[0]))
            return 0
        invalid = 0
        for path in paths:  # several (a pre-commit hook): every invalid one is named, then exit 2
            try:
                say(check(path))
            except InputError as exc:
                invalid += 1
                for line in error_lines(exc):
                    typer.echo(f"evagate: error: {line}", err=True)
        return EXIT_BAD_INPUT if invalid else 0

    run_command(body)


@suite_app.command("sample")
def suite_sample(
    env: Annotated[str, typer.Option("--env", help="environment id to sample states in")],
    base: Annotated[
        Optional[Path],
        typer.Option("--from", help="bundle of the base policy that is rolled out (default: uniform random actions)"),
    ] = None,
    k: Annotated[
        int,
        typer.Option("--k", min=1, max=MAX_START_STATES, help="number of start states (a suite takes at most 1024)"),
    ] = 5,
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
        from evagate.envs.registry import make_env
        from evagate.evaluation.measure import check_policy_runs_in
        from evagate.evaluation.rollouts import rollouts_for
        from evagate.nets.policy import Policy, uniform_policy_for
        from evagate.runtime.atomic import write_bytes_atomic

        check_output_paths({"--out": out}, [base], make_folders={"--out"})  # a file: not a folder
        refuse_existing(out, overwrite)
        adapter = make_env(env)
        policy: Policy
        policy_params: dict[str, Any] | None
        if base is None:
            policy, policy_params = uniform_policy_for(adapter.action_space), {}
        else:
            bundle = load_bundle(base)
            check_policy_runs_in(bundle, adapter)
            assert bundle.policy is not None  # check_policy_runs_in refuses a bundle without one
            policy, policy_params = bundle.policy, bundle.policy_params
        key = jax.random.PRNGKey(seed)
        states = rollouts_for(adapter).sample_states(policy, policy_params, key, k, episodes, steps)
        buffer = io.BytesIO()
        arrays = adapter.state_arrays(states)
        np.savez(buffer, **arrays)  # type: ignore[arg-type]  # numpy's stub checks **arrays against allow_pickle
        out.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out, buffer.getvalue())
        say(f"wrote {k} start states of {env} to {out}")
        return 0

    run_command(body)


@suite_app.command("schema")
def suite_schema() -> None:
    """Print the suite JSON Schema (for editor completion)."""

    def body() -> int:
        from evagate.suite import suite_json_schema

        typer.echo(json.dumps(suite_json_schema(), indent=2))
        return 0

    run_command(body)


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
        int,
        typer.Option(
            min=2,
            help="candidate start states (--deployment-share of them from mu_D; of the rest, half from the "
            "zoo's best fit policy's rollouts, half from the uniform policy's)",
        ),
    ] = 24,
    max_states: Annotated[int, typer.Option(min=1, help="at most this many start states k")] = 8,
    deployment_share: Annotated[
        float,
        typer.Option(
            min=0.0, max=1.0, help="share of the pool drawn from the deployment start distribution mu_D (its resets)"
        ),
    ] = 0.0,
    predictor: Annotated[
        str,
        typer.Option(
            help="the gate the design is for: neighbours (returns and fingerprints) or linear "
            "(ridge on the returns: fit it with --kind linear --no-fingerprint)"
        ),
    ] = "neighbours",
    gammas: Annotated[
        Optional[str],
        typer.Option(help="assessment discounts to try, comma-separated (default: SUITE's assessment gamma)"),
    ] = None,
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

        context = gate_context(suite)
        name = out.name.removesuffix(".yaml")
        written = {"--out": out, "--out (its start states)": out.with_name(f"{name}.states.npz")}
        written["--out (its plot)"] = out.with_name(f"{name}.design.png")
        check_new_outputs(written, [*suite_input_paths(context.loaded), zoo], overwrite, files=True)
        budget_list = tuple(int(b) for b in parse_floats(budgets, "--budgets", at_least=1.0))
        if choose is not None and choose not in budget_list:
            raise InputError(f"is not one of --budgets {list(budget_list)}", field="--choose")
        result = design(
            context,
            zoo,
            budget_list,
            tuple(int(h) for h in parse_floats(horizons, "--horizons", at_least=1.0)),
            tuple(int(m) for m in parse_floats(rollouts, "--rollouts", at_least=1.0)),
            pool,
            max_states,
            seed=seed,
            progress=lambda message: say(message, err=True),
            deployment_share=deployment_share,
            predictor=predictor,
            gammas=tuple(parse_floats(gammas, "--gammas", at_least=0.0, at_most=1.0)) if gammas is not None else (),
        )
        if not result.by_budget:
            raise InputError(
                "no design fits these budgets (a budget must allow at least one state of the shortest horizon)",
                field="--budgets",
            )
        budget = choose if choose is not None else max(result.by_budget)
        if budget not in result.by_budget:  # a listed budget too small for any design
            raise InputError(f"no design fits budget {budget}", field="--choose")
        chosen = result.by_budget[budget]
        states_name = f"{name}.states.npz"
        import jax

        picked = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[list(chosen.states)], result.pool_states)
        buffer = io.BytesIO()
        np.savez(buffer, **context.assessment.state_arrays(picked))
        write_bytes_atomic(out.with_name(states_name), buffer.getvalue())
        data = yaml.safe_load(suite.read_text())
        data["name"] = name
        data["assessment"].update(
            start_states=states_name, horizon=chosen.horizon, gamma=chosen.gamma, rollouts_per_state=chosen.rollouts
        )
        data["gate"].pop("predictor", None)  # the base suite's predictor does not fit the designed protocol
        header = (
            f"# Designed by `evagate suite design --suite {suite} --zoo {zoo} --budgets {budgets} --horizons "
            f"{horizons} --rollouts {rollouts} --pool {pool} --max-states {max_states}"
            + (f" --deployment-share {deployment_share:g}" if deployment_share else "")
            + (f" --predictor {predictor}" if predictor != "neighbours" else "")
            + (f" --gammas {gammas}" if gammas is not None else "")
            + f" --seed {seed}"
            + (f" --choose {choose}" if choose is not None else "")
            + "`: "
            f"{len(chosen.states)} states, H_A {chosen.horizon}, M {chosen.rollouts}"
            + (f", gamma {chosen.gamma:g}" if gammas is not None else "")
            + f" ({chosen.steps} steps per assessment); cross-validated RMSE of J_hat {chosen.cv_rmse:.4g} "
            f"over the zoo's fit split on a draw of the assessments the search did not see (on the search's "
            f"own draw: {chosen.search_rmse:.4g}; no assessment: {result.baseline_rmse:.4g}).\n"
        )
        write_text_atomic(out, header + yaml.safe_dump(data, sort_keys=False))
        png = out.with_name(f"{name}.design.png")
        design_plot(result, png, f"{name}: design over the zoo's fit split")
        for b, d in sorted(result.by_budget.items()):
            say(
                f"budget {b}: k {len(d.states)}, H_A {d.horizon}, M {d.rollouts}, gamma {d.gamma:g} ({d.steps} steps), "
                f"cross-validated RMSE {d.cv_rmse:.4g} (search's draw {d.search_rmse:.4g})"
            )
        say(f"wrote {out}, {out.with_name(states_name)} and {png}")
        return 0

    run_command(body)
