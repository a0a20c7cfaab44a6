"""Gate commands: assess, verify, calibrate, fit, inspect."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from evagate.cli.common import (
    Checkpoint,
    GatePredictorOpt,
    JsonOpt,
    OverwriteOpt,
    PredictorOpt,
    PredictorShaOpt,
    SeedOpt,
    SuiteOpt,
    app,
    check_output_paths,
    gate_context,
    load_policy_bundles,
    load_suite_file,
    refuse_existing_output,
    report_console,
    require_existing,
    run_command,
    suite_input_paths,
    trusted_predictor_choice,
    write_output,
)
from evagate.errors import EXIT_FAIL, InputError
from evagate.report.ci import junit_xml
from evagate.report.json_report import report_json


@app.command()
def assess(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    predictor: GatePredictorOpt = None,
    predictor_sha256: PredictorShaOpt = None,
    threshold: Annotated[Optional[float], typer.Option(help="override the suite's gate threshold")] = None,
    baseline: Annotated[
        Optional[Path],
        typer.Option(
            help="deployed policy's bundle: FAIL if the candidate is worse than it by more than gate.baseline_margin"
        ),
    ] = None,
    json_out: JsonOpt = None,
    junit: Annotated[
        Optional[Path],
        typer.Option("--junit", help="write a JUnit XML file (a test case per criterion; '-': to stdout)"),
    ] = None,
    markdown: Annotated[
        Optional[Path],
        typer.Option("--markdown", help="write a Markdown summary (also appended to $GITHUB_STEP_SUMMARY)"),
    ] = None,
    seed: SeedOpt = 0,
) -> None:
    """The gate: predict the deployment value from the assessment behaviour. Exit 0 PASS, 1 FAIL."""

    def body() -> int:
        require_existing({"CHECKPOINT": checkpoint, "--suite": suite, "--predictor": predictor, "--baseline": baseline})
        from evagate.bundle import load_bundle
        from evagate.gate.assess import assess as run_assess
        from evagate.gate.trust import choose_predictor, load_predictor
        from evagate.report.ci import write_markdown
        from evagate.report.terminal import render_report
        from evagate.suite import load_suite

        loaded = load_suite(suite)
        choice = choose_predictor(loaded, predictor, predictor_sha256)
        check_output_paths(
            {"--json": json_out, "--junit": junit, "--markdown": markdown},
            [checkpoint, choice.path, baseline, *suite_input_paths(loaded)],
        )
        ctx = gate_context(loaded, threshold)
        candidate = load_bundle(checkpoint)
        pred = load_predictor(choice)
        base = load_bundle(baseline) if baseline else None
        report = run_assess(candidate, pred, ctx, seed, baseline=base, predictor_pin=choice.pinned_by)
        render_report(report, report_console(json_out, junit))
        # Every view renders the same record; the verdict is decided before any of them is written.
        if json_out:
            write_output(report_json(report), json_out)
        if junit:
            write_output(junit_xml(report), junit)
        write_markdown(report, markdown)
        return report.exit_code

    run_command(body)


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
        from evagate.gate.calibration_record import ZOO, Calibration
        from evagate.report.plot import calibration_plot
        from evagate.report.record import CONFORMAL, LEMMA
        from evagate.suite import load_suite

        context = gate_context(suite)
        source = load_suite(transfer_from) if transfer_from else None
        target = out or checkpoint
        if out is not None:
            refuse_existing_output(out, overwrite)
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
                bundles = load_policy_bundles(policies or [], ctx)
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
        assert metadata.calibration is not None  # refreshed_metadata always writes one
        gate = context.loaded.suite.gate
        record = Calibration.from_metadata(metadata.calibration, str(target))
        half_widths = record.half_widths(gate.confidence, gate.zeta_bound)
        png = plot or target.with_name(target.name.removesuffix(".ckpt") + ".calibration.png")
        calibration_plot(
            [(entry.value, entry.gate_estimate) for entry in record.entries],
            half_widths,
            gate.threshold,
            png,
            f"{context.loaded.suite.name}: {len(record.entries)} calibration policies",
        )
        count = f"{record.policies} {record.provenance} polic{'y' if record.policies == 1 else 'ies'}"
        typer.echo(
            f"calibrated {target} on {count}: mean |J - J_hat| "
            f"{record.abs_errors.mean():.4g}, zeta_hat {half_widths[LEMMA]:.4g} ({gate.zeta_bound}), conformal "
            f"half-width {half_widths[CONFORMAL]:.4g} at confidence {gate.confidence:g}"
        )
        typer.echo(f"wrote {target} and {png}")
        return 0

    run_command(body)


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
        require_existing({"CHECKPOINT": checkpoint, "--suite": suite, "--predictor": predictor})
        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import own_predictor
        from evagate.gate.assess import verify as run_verify
        from evagate.report.terminal import render_verify

        loaded = load_suite_file(suite)
        check_output_paths({"--json": json_out}, [checkpoint, predictor, *suite_input_paths(loaded)])
        ctx = gate_context(loaded)
        candidate = load_bundle(checkpoint)
        pred = trusted_predictor_choice(ctx, predictor)
        if pred is None and fail_on_miss:
            # A spot-check of the gate checks the gate's predictor, never the candidate's own.
            raise InputError(
                "has no trusted interval to check: give --predictor or pin gate.predictor in the suite",
                file=str(checkpoint),
                field="--fail-on-miss",
            )
        pred = pred or own_predictor(candidate, ctx)
        report = run_verify(candidate, ctx, episodes, seed, pred)
        render_verify(report, report_console(json_out))
        if json_out:
            write_output(report_json(report), json_out)
        if fail_on_miss and report.covered is False:
            report_console(json_out).print(
                "[bold red]MISS[/bold red]: the interval does not cover the Monte Carlo J (exit 1)"
            )
            return EXIT_FAIL
        return 0

    run_command(body)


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

        context = gate_context(suite)
        refuse_existing_output(out, overwrite)
        if (zoo is None) == (not policies and not ctx.args):
            raise InputError("give either --policies or --zoo", field="--policies")
        if zoo is not None:
            from evagate.population.manifest import check_zoo_fits, member_record, read_manifest

            manifest = read_manifest(zoo)
            check_zoo_fits(manifest, context, zoo)
            names = manifest.names("fit")
            if len(names) < 2:
                raise InputError(
                    f"has {len(names)} fit members; a fit needs at least 2", file=str(zoo), field="members"
                )
            records = [member_record(zoo, manifest, name) for name in names]
            groups = [manifest.members[name].group for name in names]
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
            bundles = load_policy_bundles(policies or [], ctx)
            metadata, params = fit_linear_predictor(bundles, context, seed, intercept)
            count = len(bundles)
        save_bundle(out, metadata, predictor_params=params, overwrite=overwrite)
        assert metadata.predictor is not None and metadata.training is not None  # every fit records both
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

    run_command(body)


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

    run_command(body)
