"""Gate commands: assess, verify, calibrate, fit."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from evagate.cli.common import (
    REPORT_FOLDER_SUMMARY,
    Candidates,
    Checkpoint,
    ErrorOutputs,
    GatePredictorOpt,
    JsonOpt,
    OverwriteOpt,
    PredictorOpt,
    PredictorShaOpt,
    SeedOpt,
    SuiteOpt,
    app,
    gate_context,
    load_policy_bundles,
    load_suite_file,
    report_console,
    run_command,
    say,
    suite_file_inputs,
    suite_input_paths,
    trusted_predictor_choice,
    write_output,
    write_summary,
)
from evagate.cli.paths import (
    check_new_outputs,
    check_output_paths,
    path_exists,
    refuse_replacing_inputs,
    require_existing,
    to_stdout,
)
from evagate.errors import EXIT_FAIL, InputError
from evagate.report.ci import batch_markdown, junit_xml

MAX_REPORT_FILE_BYTES = 16 * 1024 * 1024


def report_file_stem(candidate: Path) -> str:
    """The name of a candidate's report in `--report-dir` (NAME.json for NAME.ckpt): the name of the
    folder it is, so `.` or `dir/` name their folder."""
    name = candidate.absolute().resolve().name if candidate.name in ("", ".", "..") else candidate.name
    return name.removesuffix(".ckpt") or name


def check_report_folder(folder: Path, outputs: dict[str, Optional[Path]]) -> None:
    """`--report-dir` is new, or a folder of candidates' gate reports and `summary.md` (one an
    earlier run wrote): each run rewrites it and removes the reports it no longer holds, so a
    folder holding anything else, or another output of the run, is refused before any work."""
    exists = path_exists(folder, "--report-dir")
    if folder.is_symlink() and not exists:
        raise InputError("is a link to nothing; give a folder", file=str(folder), field="--report-dir")
    for option, path in outputs.items():
        if path is not None and not to_stdout(path) and path.resolve().is_relative_to(folder.resolve()):
            raise InputError(
                f"is inside --report-dir {folder}, which each run rewrites; write it elsewhere",
                file=str(path),
                field=option,
            )
    if not exists:
        return
    if not folder.is_dir():
        raise InputError("is not a folder", file=str(folder), field="--report-dir")
    foreign = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):  # hidden: left alone, as the rewrite leaves it
            continue
        if entry.name == REPORT_FOLDER_SUMMARY and entry.is_file():
            continue
        record = None
        if entry.suffix == ".json" and entry.is_file() and entry.stat().st_size <= MAX_REPORT_FILE_BYTES:
            try:
                record = json.loads(entry.read_bytes())
            except ValueError:
                pass
        if not (isinstance(record, dict) and "schema_version" in record and record.get("kind") == "assess"):
            foreign.append(entry.name)
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise InputError(
            f"holds files that are not candidates' gate reports ({shown}); each run rewrites the folder, "
            "so give a new one",
            file=str(folder),
            field="--report-dir",
        )


@app.command()
def assess(
    checkpoints: Candidates,
    suite: SuiteOpt,
    predictor: GatePredictorOpt = None,
    predictor_sha256: PredictorShaOpt = None,
    threshold: Annotated[Optional[float], typer.Option(help="override the suite's gate threshold")] = None,
    baseline: Annotated[
        Optional[Path],
        typer.Option(
            help="deployed policy's bundle: FAIL unless the candidate's lower end reaches its J_hat "
            "minus gate.baseline_margin"
        ),
    ] = None,
    rank: Annotated[
        bool,
        typer.Option(
            "--rank",
            help="rank several candidates by the interval's lower end; exit 0 when the best one passes "
            "(without it: when every one does)",
        ),
    ] = False,
    json_out: JsonOpt = None,
    junit: Annotated[
        Optional[Path],
        typer.Option("--junit", help="write a JUnit XML file (a test case per criterion; '-': to stdout)"),
    ] = None,
    markdown: Annotated[
        Optional[Path],
        typer.Option(
            "--markdown", help="write a Markdown summary (also appended to $GITHUB_STEP_SUMMARY; '-': to stdout)"
        ),
    ] = None,
    report_dir: Annotated[
        Optional[Path],
        typer.Option("--report-dir", help="write each candidate's JSON report here, NAME.json, and summary.md"),
    ] = None,
    history: Annotated[
        Optional[Path],
        typer.Option("--history", help="append this run's record to a JSON-lines ledger (evagate report history)"),
    ] = None,
    seed: SeedOpt = 0,
) -> None:
    """The gate: predict the deployment value from the assessment behaviour. Exit 0 PASS, 1 FAIL."""
    outputs = ErrorOutputs("assess", json=json_out, junit=junit, markdown=markdown, report_dir=report_dir, seed=seed)

    def body() -> int:
        if to_stdout(history):
            raise InputError("a ledger is a file that each run appends to, not stdout ('-')", field="--history")
        if report_dir is not None and to_stdout(report_dir):
            raise InputError("is a folder the reports are written to, not stdout ('-')", field="--report-dir")
        names = [report_file_stem(path) for path in checkpoints]
        if report_dir is not None:
            shared = sorted({name for name in names if names.count(name) > 1})
            if shared:
                sharing = [str(path) for path, name in zip(checkpoints, names, strict=True) if name == shared[0]]
                raise InputError(
                    f"candidates {', '.join(sharing)} would share the report file {shared[0]}.json; "
                    "give each candidate its own name",
                    field="--report-dir",
                )
        require_existing({"--suite": suite})
        from evagate.api import assess_many, suite_context
        from evagate.gate.trust import choose_predictor, pinned_path
        from evagate.report.ci import markdown_text, step_summary_path
        from evagate.report.history import append_record, check_ledger
        from evagate.report.terminal import render_batch, render_report
        from evagate.runtime.atomic import rewrite_folder
        from evagate.suite import load_suite

        loaded = load_suite(suite)
        # The report paths are checked, and armed for an error record, before the inputs are looked
        # for: a CI job whose candidate is missing still gets a record saying so.
        inputs = [*checkpoints, predictor, pinned_path(loaded), baseline, *suite_input_paths(loaded)]
        reports: dict[str, Optional[Path]] = {"--json": json_out, "--junit": junit, "--markdown": markdown}
        reports["--history"] = history
        step_summary = step_summary_path()
        if step_summary is not None and markdown is not None and not to_stdout(markdown):
            if step_summary.resolve() == markdown.resolve():
                step_summary = None  # --markdown writes that file: one copy, not two
        reports["$GITHUB_STEP_SUMMARY"] = step_summary
        in_folder: dict[str, Optional[Path]] = {}
        if report_dir is not None:
            check_report_folder(report_dir, reports)
            in_folder = {f"--report-dir {name}.json": report_dir / f"{name}.json" for name in names}
            in_folder[f"--report-dir {REPORT_FOLDER_SUMMARY}"] = report_dir / REPORT_FOLDER_SUMMARY
        check_output_paths(reports | in_folder, inputs, make_folders=in_folder.keys())
        if history is not None:
            check_ledger(history)
        outputs.arm(step_summary)
        for path in checkpoints:
            require_existing({"CHECKPOINT": path})
        require_existing({"--predictor": predictor, "--baseline": baseline})
        choice = choose_predictor(loaded, predictor, predictor_sha256)
        batch = assess_many(
            checkpoints,
            suite_context(loaded, threshold),
            choice.path,
            predictor_sha256=predictor_sha256,
            baseline=baseline,
            seed=seed,
            rank=rank,
        )
        record = batch.reports[0] if len(checkpoints) == 1 else batch
        # Every view renders the same record; the verdict is decided before any of them is written,
        # and the files are written before the terminal shows it, so a run that cannot write one
        # (a full disk: exit 3) never shows "PASS (exit 0)" first.
        if json_out:
            write_output(record.to_json(), json_out)
        if junit:
            write_output(junit_xml(record), junit)
        write_summary(markdown_text(record), markdown, step_summary)
        if report_dir is not None:
            files = {f"{report_file_stem(Path(r.checkpoint.path))}.json": r.to_json().encode() for r in batch.reports}
            rewrite_folder(report_dir, files | {REPORT_FOLDER_SUMMARY: batch_markdown(batch).encode()})
        if history is not None:
            append_record(history, record)
        console = report_console(json_out, junit, markdown)
        if len(checkpoints) == 1:
            render_report(batch.reports[0], console)
        else:
            render_batch(batch, console)
        return record.exit_code

    run_command(body, outputs)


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
        from evagate.api import calibrate as run_calibrate
        from evagate.api import suite_context
        from evagate.report.record import CONFORMAL, LEMMA

        require_existing({"--transfer-from": transfer_from})
        fitted_suite = suite_file_inputs(transfer_from) if transfer_from is not None else []  # a suite file
        read = [*suite_file_inputs(suite), *(policies or []), zoo, *fitted_suite]
        refuse_replacing_inputs({"--out": out}, read)
        target = out if out is not None else checkpoint
        png = plot or target.with_name(target.name.removesuffix(".ckpt") + ".calibration.png")
        # Both checked before any work (the plot's default path too), so a run that cannot write
        # them stops here, not after its rollouts with the bundle already replaced.
        new_out = {"--out": out} if out is not None and not os.path.lexists(out) else {}
        made = {"--out"} | ({"--plot"} if plot is None else set())  # the bundle's folder is made for both
        check_output_paths({"--plot": png, **new_out}, [checkpoint, *read], make_folders=made)
        context = suite_context(suite)
        done = run_calibrate(
            checkpoint,
            context,
            zoo=zoo,
            policies=load_policy_bundles(policies or [], ctx),
            episodes=episodes,
            rollouts_per_state=rollouts_per_state,
            append=append,
            transfer_from=transfer_from,
            out=out,
            plot=png,
            overwrite=overwrite,
            seed=seed,
        )
        target, record, half_widths = done.path, done.record, done.half_widths
        gate = context.loaded.suite.gate
        count = f"{record.policies} {record.provenance} polic{'y' if record.policies == 1 else 'ies'}"
        say(
            f"calibrated {target} on {count}: mean |J - J_hat| "
            f"{record.abs_errors.mean():.4g}, zeta_hat {half_widths[LEMMA]:.4g} ({gate.zeta_bound}), conformal "
            f"half-width {half_widths[CONFORMAL]:.4g} at confidence {gate.confidence:g}"
        )
        say(f"wrote {target} and {png}")
        if gate.rule == "lower-bound" and not math.isfinite(half_widths[gate.interval]):
            from evagate.gate.certify import unbounded_reason

            reason = unbounded_reason(gate.interval, record.policies, gate.confidence, gate.zeta_bound)
            typer.echo(
                f"evagate: warning: the suite's {gate.interval} interval is unbounded ({reason}): every candidate "
                "will FAIL its lower-bound rule",
                err=True,
            )
        return 0

    run_command(body)


@app.command()
def verify(
    checkpoint: Checkpoint,
    suite: SuiteOpt,
    episodes: Annotated[
        int,
        typer.Option(
            min=2, max=1_000_000, help="Monte Carlo episodes in the deployment env (2 or more: J has a standard error)"
        ),
    ] = 1000,
    predictor: PredictorOpt = None,
    predictor_sha256: PredictorShaOpt = None,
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

    outputs = ErrorOutputs("verify", json=json_out, seed=seed)

    def body() -> int:
        require_existing({"CHECKPOINT": checkpoint, "--suite": suite, "--predictor": predictor})
        from evagate.bundle import load_bundle
        from evagate.evaluation.measure import own_predictor
        from evagate.gate.assess import verify as run_verify
        from evagate.gate.trust import check_not_self_judged
        from evagate.report.terminal import render_verify

        loaded = load_suite_file(suite)
        check_output_paths({"--json": json_out}, [checkpoint, predictor, *suite_input_paths(loaded)])
        outputs.arm()
        ctx = gate_context(loaded)
        candidate = load_bundle(checkpoint)
        trusted = trusted_predictor_choice(ctx, predictor, predictor_sha256)
        if fail_on_miss:
            # A spot-check of the gate checks the gate's predictor, never the candidate's own.
            if trusted is None:
                raise InputError(
                    "has no trusted interval to check: give --predictor or pin gate.predictor in the suite",
                    file=str(checkpoint),
                    field="--fail-on-miss",
                )
            check_not_self_judged(candidate.sha256, trusted[0].sha256, trusted[1], str(checkpoint))
        pred = trusted[0] if trusted is not None else own_predictor(candidate, ctx)
        if pred is None and candidate.predictor is not None:
            typer.echo(
                f"evagate: note: {checkpoint}'s own predictor was fitted for another suite's protocol, so there "
                "is no prediction to check (give --predictor)",
                err=True,
            )
        report = run_verify(candidate, ctx, episodes, seed, pred)
        render_verify(report, report_console(json_out))
        if json_out:
            write_output(report.to_json(), json_out)
        if fail_on_miss and report.covered is False:
            report_console(json_out).print(
                "[bold red]MISS[/bold red]: the interval does not cover the Monte Carlo J (exit 1)"
            )
            return EXIT_FAIL
        return 0

    run_command(body, outputs)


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
        Optional[str],
        typer.Option(
            help="with --zoo: neighbours (the nearest fitted policies' mean J; the default), linear (Eq. 51, ridge) "
            "or transformer (appendix B); from --policies the fit is linear",
            show_default=False,
        ),
    ] = None,
    fingerprint: Annotated[
        bool,
        typer.Option(
            help="with --zoo and the linear kind: also read the policy's action distribution at the assessment start "
            "states (white-box)"
        ),
    ] = True,
    steps: Annotated[int, typer.Option(min=1, help="with --kind transformer: Adam steps")] = 3000,
    intercept: Annotated[
        Optional[bool],
        typer.Option(
            help="with --policies: fit an intercept b (Eq. 51); off (the default): minimum-norm w only",
            show_default=False,
        ),
    ] = None,
    overwrite: OverwriteOpt = False,
    seed: SeedOpt = 0,
) -> None:
    """Fit a predictor on existing policies (a zoo's fit split, or --policies): assessment behaviour -> J."""

    def body() -> int:
        from evagate.api import fit as run_fit

        check_new_outputs({"--out": out}, [*suite_file_inputs(suite), *(policies or []), zoo], overwrite)
        fitted = run_fit(
            suite,
            zoo=zoo,
            policies=load_policy_bundles(policies or [], ctx),
            kind=kind,
            fingerprint=fingerprint,
            steps=steps,
            intercept=intercept,
            seed=seed,
            out=out,
            overwrite=overwrite,
        )
        metadata, params, count = fitted.metadata, fitted.params, fitted.policies
        assert metadata.predictor is not None and metadata.training is not None  # every fit records both
        if metadata.predictor.kind == "transformer":
            say(
                f"fitted a transformer predictor on {count} policies: final training MSE "
                f"{metadata.training['final_loss']:.4g}"
            )
        elif metadata.predictor.kind == "neighbours":
            scores = metadata.training["cv_mse"].values()
            checked = (
                f"cross-validated squared error {min(scores):.4g}"
                if scores
                else "not cross-validated: the fit split holds one training-run group"
            )
            say(
                f"fitted a neighbours predictor on {count} policies: {metadata.predictor.config['neighbours']} "
                f"neighbours ({checked})"
            )
        else:
            w = ", ".join(f"{x:.6g}" for x in params["w"])
            extra = f" and {len(params['v'])} fingerprint weights" if "v" in params else ""
            say(f"fitted a linear predictor on {count} policies: w = ({w}){extra}, b = {float(params['b']):.6g}")
        say(f"wrote {out}")
        return 0

    run_command(body)
