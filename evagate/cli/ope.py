"""Off-policy evaluation commands: log, ope, compare."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from evagate.cli.common import (
    Checkpoint,
    ErrorOutputs,
    JsonOpt,
    OverwriteOpt,
    PredictorOpt,
    SeedOpt,
    SuiteOpt,
    app,
    gate_context,
    load_suite_file,
    report_console,
    run_command,
    say,
    suite_file_inputs,
    suite_input_paths,
    trusted_predictor_choice,
    write_output,
)
from evagate.cli.paths import check_output_paths, require_existing
from evagate.errors import InputError
from evagate.runtime.atomic import refuse_existing


@app.command("log")
def log_behaviour(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="logged-data .npz to write (keys: obs, actions, rewards, behaviour_probs or "
            "behaviour_log_probs, lengths, env, horizon, format_version)",
        ),
    ],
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
        from evagate.evaluation.measure import check_policy_runs_in
        from evagate.evaluation.rollouts import require_jittable
        from evagate.ope.collect import log_behaviour as collect
        from evagate.ope.data import save_logged

        check_output_paths({"--out": out}, [checkpoint, *suite_file_inputs(suite)], make_folders={"--out"})
        refuse_existing(out, overwrite)
        ctx = gate_context(suite)
        require_jittable(ctx.deployment, "evagate log", str(suite), "deployment.env")
        bundle = load_bundle(checkpoint)
        check_policy_runs_in(bundle, ctx.deployment)
        assert bundle.policy is not None  # check_policy_runs_in refuses a bundle without one
        data = collect(
            ctx.deployment,
            bundle.policy,
            bundle.policy_params,
            jax.random.PRNGKey(seed),
            episodes,
            ctx.loaded.suite.deployment.horizon,
            epsilon,
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        save_logged(out, data)
        say(f"wrote {data.trajectories} trajectories ({data.steps} steps) of {data.env} to {out}")
        return 0

    run_command(body)


# The bootstrap's options, shared by `ope` and `compare`.
ResamplesOpt = Annotated[int, typer.Option(min=2, max=100_000, help="bootstrap resamples for TIS/WIS/PDIS/WPDIS")]
ModelResamplesOpt = Annotated[
    int, typer.Option(min=2, max=1_000, help="bootstrap refits of FQE (serving FQE, DR, WDR)")
]


@app.command()
def ope(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    data: Annotated[Path, typer.Option("--data", help="logged behaviour data (.npz, from evagate log)")],
    estimators: Annotated[
        str, typer.Option(help="comma-separated: fqe, tis, wis, pdis, wpdis, dr, wdr")
    ] = "fqe,tis,pdis,dr",
    resamples: ResamplesOpt = 1000,
    model_resamples: ModelResamplesOpt = 20,
    json_out: JsonOpt = None,
    seed: SeedOpt = 0,
) -> None:
    """Off-policy estimates of the checkpoint's J from logged data, each with a bootstrap interval."""

    outputs = ErrorOutputs("ope", json=json_out, seed=seed)

    def body() -> int:
        require_existing({"CHECKPOINT": checkpoint, "--suite": suite, "--data": data})
        from evagate.bundle import load_bundle
        from evagate.ope.data import load_logged
        from evagate.ope.evaluate import ope_report, parse_estimators
        from evagate.report.terminal import render_ope

        names = parse_estimators(estimators)
        loaded = load_suite_file(suite)
        check_output_paths({"--json": json_out}, [checkpoint, data, *suite_input_paths(loaded)])
        outputs.arm()
        ctx = gate_context(loaded)
        candidate = load_bundle(checkpoint)
        logged = load_logged(data)
        report = ope_report(candidate, ctx, logged, str(data), names, seed, resamples, model_resamples)
        render_ope(report, report_console(json_out))
        if json_out:
            write_output(report.to_json(), json_out)
        return 0

    run_command(body, outputs)


@app.command()
def compare(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    data: Annotated[Optional[Path], typer.Option("--data", help="logged behaviour data for OPE (.npz)")] = None,
    estimators: Annotated[
        Optional[str], typer.Option(help="with --data: OPE estimators, comma-separated \\[default: fqe,tis,pdis,dr]")
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=0, max=1_000_000, help="Monte Carlo episodes for the truth (0: skip)")
    ] = 1000,
    predictor: PredictorOpt = None,
    resamples: ResamplesOpt = 1000,
    model_resamples: ModelResamplesOpt = 20,
    json_out: JsonOpt = None,
    seed: SeedOpt = 0,
) -> None:
    """The predictor's J beside OPE estimates and the Monte Carlo truth, for one candidate."""

    outputs = ErrorOutputs("compare", json=json_out, seed=seed)

    def body() -> int:
        require_existing({"CHECKPOINT": checkpoint, "--suite": suite, "--data": data, "--predictor": predictor})
        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import own_predictor
        from evagate.gate.compare import compare as run_compare
        from evagate.ope.data import load_logged
        from evagate.ope.evaluate import parse_estimators
        from evagate.report.terminal import render_compare

        if estimators is not None and data is None:
            raise InputError("the estimators read logged behaviour data: give --data too", field="--estimators")
        names = parse_estimators(estimators or "fqe,tis,pdis,dr") if data else ()
        loaded = load_suite_file(suite)
        check_output_paths({"--json": json_out}, [checkpoint, predictor, data, *suite_input_paths(loaded)])
        outputs.arm()
        ctx = gate_context(loaded)
        candidate = load_bundle(checkpoint)
        trusted = trusted_predictor_choice(ctx, predictor)
        pred = trusted[0] if trusted is not None else own_predictor(candidate, ctx)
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
        render_compare(report, report_console(json_out))
        if json_out:
            write_output(report.to_json(), json_out)
        return 0

    run_command(body, outputs)
