"""The Python API: what the commands do, as functions that return records (docs/python-api.md).

    import evagate
    report = evagate.assess("candidate.ckpt", "suites/breakout-designed.yaml")
    report.passed, report.estimate.j_hat, report.to_json()

Paths may be `str` or `pathlib.Path`; a suite may also be a loaded suite or a built `SuiteContext`,
and a candidate a loaded bundle. Nothing here prints or exits: bad input raises
`evagate.errors.InputError` (or another `EvagateError`), as the commands' exit code 2 does, and a
failed computation `RuntimeFailure` (exit 3). The trust model is the command's: a candidate is
judged by the suite's pinned predictor or by the one named here, never by its own.
"""

from __future__ import annotations

import dataclasses
import math
import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

from evagate.errors import InputError, RuntimeFailure
from evagate.runtime.atomic import refuse_existing, remove_staging_leftovers
from evagate.runtime.limits import MAX_EPISODES, MAX_STEPS, check_count, check_number, check_seed

if TYPE_CHECKING:
    from evagate.bundle import Bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.report.record import BatchReport, Report, VerifyReport
    from evagate.suite import LoadedSuite

PathLike = Union[str, "os.PathLike[str]"]
SuiteLike = Union[PathLike, "LoadedSuite", "SuiteContext"]
BundleLike = Union[PathLike, "Bundle"]


def suite_context(suite: SuiteLike, threshold: float | None = None) -> SuiteContext:
    """A suite's environments, built once (pass the result to several calls to share them).
    `threshold` overrides the gate's threshold; the suite's hashes stay those of the file."""
    from evagate.evaluation.measure import SuiteContext
    from evagate.suite import LoadedSuite, load_suite

    if isinstance(suite, SuiteContext):
        if threshold is None:
            return suite
        loaded = suite.loaded
    else:
        loaded = suite if isinstance(suite, LoadedSuite) else load_suite(Path(suite))
    if threshold is not None:
        if not math.isfinite(check_number(threshold, "threshold")):
            raise InputError(f"must be a finite number, not {threshold}", field="threshold")
        gate = loaded.suite.gate.model_copy(update={"threshold": threshold})
        loaded = dataclasses.replace(loaded, suite=loaded.suite.model_copy(update={"gate": gate}))
    return SuiteContext.build(loaded)


def _bundle(value: BundleLike) -> Bundle:
    from evagate.bundle import Bundle, load_bundle

    return value if isinstance(value, Bundle) else load_bundle(Path(value))


def _a_list(values: Sequence[BundleLike], field: str) -> Sequence[BundleLike]:
    """Several bundles: a list, not one path (whose characters would be read as paths)."""
    if isinstance(values, str | Path) or not isinstance(values, Sequence):
        raise InputError(f"must be a list of bundles, not {values!r}", field=field)
    return values


def _bundles(values: Sequence[BundleLike], field: str) -> list[Bundle]:
    return [_bundle(value) for value in _a_list(values, field)]


def _judge(ctx: SuiteContext, predictor: BundleLike | None, predictor_sha256: str | None):
    """The trusted predictor and who pinned it (`evagate.gate.trust`)."""
    from evagate.bundle import Bundle
    from evagate.gate.trust import check_pin, choose_predictor, load_predictor

    given = predictor.path if isinstance(predictor, Bundle) else None if predictor is None else Path(predictor)
    choice = choose_predictor(ctx.loaded, given, predictor_sha256)
    if isinstance(predictor, Bundle):  # loaded by the caller: still held to its pin
        check_pin(choice, predictor.sha256)
        return predictor, choice.pinned_by
    return load_predictor(choice), choice.pinned_by


def assess(
    candidate: BundleLike,
    suite: SuiteLike,
    predictor: BundleLike | None = None,
    *,
    predictor_sha256: str | None = None,
    threshold: float | None = None,
    baseline: BundleLike | None = None,
    seed: int = 0,
) -> Report:
    """Gate one candidate: `evagate assess`. `predictor`: the judging bundle (default: the suite's
    pinned `gate.predictor`); `predictor_sha256` pins it. Returns the report (`.passed`,
    `.verdict`, `.estimate`, `.to_json()`)."""
    batch = assess_many(
        [candidate],
        suite,
        predictor,
        predictor_sha256=predictor_sha256,
        threshold=threshold,
        baseline=baseline,
        seed=seed,
    )
    return batch.reports[0]


def assess_many(
    candidates: Sequence[BundleLike],
    suite: SuiteLike,
    predictor: BundleLike | None = None,
    *,
    predictor_sha256: str | None = None,
    threshold: float | None = None,
    baseline: BundleLike | None = None,
    seed: int = 0,
    rank: bool = False,
) -> BatchReport:
    """Gate several candidates in one process (`evagate assess A B ... [--rank]`): the suite's
    environments, the predictor and the compiled kernels are shared, and every candidate is
    assessed with the same seed, so they meet the same assessment draws. With `rank`, the
    candidates are ordered by the lower end of the suite's interval (PASS first, then J_hat), and
    the batch passes when at least one candidate does; without it, when every one does."""
    from evagate.gate.assess import assess as run_assess
    from evagate.report.record import batch_report
    from evagate.runtime.progress import advance

    if not _a_list(candidates, "candidates"):
        raise InputError("needs at least one candidate", field="CHECKPOINT")
    check_seed(seed)
    ctx = suite_context(suite, threshold)
    judge, pinned_by = _judge(ctx, predictor, predictor_sha256)
    base = None if baseline is None else _bundle(baseline)
    reports = []
    for index, candidate in enumerate(candidates):
        if len(candidates) > 1:
            advance("candidates gated", index, len(candidates))
        reports.append(run_assess(_bundle(candidate), judge, ctx, seed, baseline=base, predictor_pin=pinned_by))
    return batch_report(reports, rank, seed)


def verify(
    candidate: BundleLike,
    suite: SuiteLike,
    predictor: BundleLike | None = None,
    *,
    predictor_sha256: str | None = None,
    episodes: int = 1000,
    seed: int = 0,
) -> VerifyReport:
    """The Monte Carlo truth beside the prediction: `evagate verify`. `predictor`: the bundle whose
    interval is checked, held to the suite's pin and to `predictor_sha256` as in `assess` (default:
    the suite's pinned predictor, else the candidate's own)."""
    from evagate.evaluation.measure import own_predictor
    from evagate.gate.assess import verify as run_verify
    from evagate.gate.trust import optional_predictor

    check_count(episodes, "episodes", 2, MAX_EPISODES)
    check_seed(seed)
    ctx = suite_context(suite)
    bundle = _bundle(candidate)
    judge: Bundle | None
    if predictor is None and optional_predictor(ctx.loaded, None, predictor_sha256) is None:
        judge = own_predictor(bundle, ctx)
    else:
        judge, _ = _judge(ctx, predictor, predictor_sha256)
    return run_verify(bundle, ctx, episodes, seed, judge)


@dataclasses.dataclass(frozen=True)
class Fitted:
    """A fitted predictor: its bundle metadata and parameters, and the bundle path once saved."""

    metadata: Any
    params: Any
    policies: int  # the policies it was fitted on
    path: Path | None = None

    def save(self, path: PathLike, overwrite: bool = False) -> Fitted:
        from evagate.bundle import save_bundle

        save_bundle(Path(path), self.metadata, predictor_params=self.params, overwrite=overwrite)
        return dataclasses.replace(self, path=Path(path))


PREDICTOR_KINDS = ("neighbours", "linear", "transformer")


def fit(
    suite: SuiteLike,
    *,
    zoo: PathLike | None = None,
    policies: Sequence[BundleLike] = (),
    kind: str | None = None,
    fingerprint: bool = True,
    steps: int = 3000,
    intercept: bool | None = None,
    seed: int = 0,
    out: PathLike | None = None,
    overwrite: bool = False,
) -> Fitted:
    """Fit a predictor (`evagate fit`): on a zoo's fit split (`kind`: neighbours, the default,
    linear or transformer), or the linear predictor of Eq. 51 on `policies` (with or without an
    `intercept`, default without). A setting that does not apply to the source given is refused,
    not ignored. Saved to `out` when given."""
    from evagate.evaluation.fit import fit_linear_predictor, fit_zoo_neighbours, fit_zoo_predictor, fit_zoo_transformer

    if (zoo is None) == (not policies):
        raise InputError("give either --policies or --zoo", field="--policies")
    check_seed(seed)
    if zoo is None and kind not in (None, "linear"):
        raise InputError(f"'{kind}' needs --zoo; from --policies the fit is linear (Eq. 51)", field="--kind")
    if zoo is not None and intercept is not None:
        raise InputError("applies to a fit from --policies; a zoo's linear fit always has one", field="--intercept")
    kind = kind or "neighbours"
    if out is not None:
        refuse_existing(Path(out), overwrite)
    ctx = suite_context(suite)
    if zoo is not None:
        from evagate.population.manifest import check_zoo_fits, member_record, read_manifest

        folder = Path(zoo)
        manifest = read_manifest(folder)
        check_zoo_fits(manifest, ctx, folder)
        names = manifest.names("fit")
        if len(names) < 2:
            raise InputError(f"has {len(names)} fit members; a fit needs at least 2", file=str(folder), field="members")
        records = [member_record(folder, manifest, name) for name in names]
        groups = [manifest.members[name].group for name in names]
        if kind == "neighbours":
            metadata, params = fit_zoo_neighbours(records, groups, ctx, fingerprint, folder.name)
        elif kind == "linear":
            metadata, params = fit_zoo_predictor(records, groups, ctx, fingerprint, folder.name)
        elif kind == "transformer":
            metadata, params = fit_zoo_transformer(records, ctx, seed, steps, source=folder.name)
        else:
            raise InputError(f"'{kind}' is not a predictor kind ({', '.join(PREDICTOR_KINDS)})", field="--kind")
        fitted = Fitted(metadata, params, len(records))
    else:
        bundles = _bundles(policies, "policies")
        metadata, params = fit_linear_predictor(bundles, ctx, seed, bool(intercept))
        fitted = Fitted(metadata, params, len(bundles))
    return fitted if out is None else fitted.save(out, overwrite)


@dataclasses.dataclass(frozen=True)
class Calibrated:
    """A refreshed calibration: the bundle written, and its record (`evagate.gate.calibration_record`)."""

    path: Path
    record: Any  # Calibration
    half_widths: dict[str, float]  # by interval kind, at the suite's confidence and zeta bound
    plot: Path | None = None  # the PNG of J_hat against J, where one was asked for


def calibrate(
    predictor: BundleLike,
    suite: SuiteLike,
    *,
    zoo: PathLike | None = None,
    policies: Sequence[BundleLike] = (),
    episodes: int | None = None,
    rollouts_per_state: int = 2,
    append: bool = False,
    transfer_from: PathLike | None = None,
    out: PathLike | None = None,
    plot: PathLike | None = None,
    overwrite: bool = False,
    seed: int = 0,
) -> Calibrated:
    """Refresh a predictor's calibration (`evagate calibrate`), from a zoo's calibration split or
    from held-out `policies`; written to `out`, or in place (atomically, locked against a second
    writer). `predictor`: its path, or the bundle loaded from it (read again under the lock).
    `plot`: a PNG of J_hat against J (`evagate.report.plot.calibration_plot`), drawn before the
    bundle is written and put in place after it, so a plot that cannot be written leaves the bundle
    as it was."""
    from evagate.bundle import Bundle, bundle_write_lock, load_bundle, save_bundle
    from evagate.gate.calibrate import calibration_record, refreshed_metadata, zoo_calibration_record
    from evagate.gate.calibration_record import ZOO, Calibration
    from evagate.report.plot import calibration_plot
    from evagate.runtime.atomic import hidden_sibling, named_write_failure
    from evagate.suite import load_suite

    if (zoo is None) == (not policies):
        raise InputError("give either --policies or --zoo", field="--policies")
    if append and transfer_from is not None:  # before any rollout: the record could not be kept
        raise InputError(
            "cannot keep calibration measured on another deployment environment (drop --append)", field="--append"
        )
    check_count(rollouts_per_state, "--rollouts-per-state", 1)
    if episodes is not None:
        check_count(episodes, "episodes", 2, MAX_EPISODES)
    check_seed(seed)
    if isinstance(predictor, Bundle):
        predictor = predictor.path
    policy_bundles = _bundles(policies, "policies") if zoo is None else []
    ctx = suite_context(suite)
    source = load_suite(Path(transfer_from)) if transfer_from is not None else None
    target = Path(out) if out is not None else Path(predictor)
    if out is not None:
        refuse_existing(target, overwrite)
    # Locked from the read to the write: a second calibrate of the same bundle is refused, so
    # neither one's record is lost.
    with bundle_write_lock(target):
        remove_staging_leftovers(target.absolute().parent, of=target.name)  # a killed calibrate's
        bundle = load_bundle(Path(predictor))
        if zoo is not None:
            if source is not None:
                raise InputError("a zoo was measured on its own suite; it cannot calibrate a transfer", field="--zoo")
            entries = zoo_calibration_record(bundle, Path(zoo), ctx)
            metadata = refreshed_metadata(bundle, entries, ctx, seed, append, provenance=ZOO, source=Path(zoo).name)
        else:
            entries = calibration_record(
                bundle,
                policy_bundles,
                ctx,
                seed,
                episodes,
                transfer_from=source,
                rollouts_per_state=rollouts_per_state,
            )
            metadata = refreshed_metadata(bundle, entries, ctx, seed, append, transfer_from=source)
        assert metadata.calibration is not None  # refreshed_metadata always writes one
        gate = ctx.loaded.suite.gate
        record = Calibration.from_metadata(metadata.calibration, str(target))
        half_widths = record.half_widths(gate.confidence, gate.zeta_bound)
        png = Path(plot) if plot is not None else None
        staged_plot = None
        if png is not None:
            remove_staging_leftovers(png.absolute().parent, of=png.name)  # a killed calibrate's plot
            staged_plot = hidden_sibling(png, f"tmp-{uuid.uuid4().hex[:8]}")
            try:
                calibration_plot(
                    [(entry.value, entry.gate_estimate) for entry in record.entries],
                    half_widths,
                    gate.threshold,
                    staged_plot,
                    f"{target.name} on {ctx.loaded.suite.name}:\n{len(record.entries)} {record.provenance} "
                    f"calibration policies, {gate.confidence:.0%}",
                )
            except RuntimeFailure as failed:  # named for the plot the user asked for, not its staging file
                raise RuntimeFailure(failed.message, file=str(png)) from None
        try:
            # Atomic: the path holds the old bundle or the refreshed one at every instant.
            save_bundle(
                target,
                metadata,
                policy_params=bundle.policy_params,
                predictor_params=bundle.predictor_params,
                overwrite=True,
            )
            if staged_plot is not None and png is not None:
                with named_write_failure(png):
                    os.replace(staged_plot, png)
        finally:
            if staged_plot is not None:
                staged_plot.unlink(missing_ok=True)
    return Calibrated(target, record, half_widths, png)


def training_spec(
    ctx: SuiteContext,
    *,
    steps: int,
    beta: float | Sequence[float] = 0.01,
    seeds: int = 1,
    seed: int = 0,
    frozen_predictor: PathLike | None = None,
    checkpoint_every: int = 50,
    **config: Any,
):
    """What `train` runs (`evagate.train.driver.TrainSpec`): the suite's training configuration
    with `config`'s fields replaced (`evagate.train.config.TrainConfig`: lr, num_envs,
    population_copies, ...), and the seeds and betas trained together."""
    import dataclasses
    import math

    from evagate.train.config import TrainConfig
    from evagate.train.driver import TrainSpec, config_for_suite

    check_count(steps, "steps", 1, MAX_STEPS)
    check_count(seeds, "seeds", 1)
    check_seed(seed, "seed", seeds)
    check_count(checkpoint_every, "checkpoint_every", 1)
    if isinstance(beta, str) or not isinstance(beta, int | float | Sequence):
        raise InputError(f"must be a number or a list of numbers, not {beta!r}", field="--beta")
    betas = (
        (check_number(beta, "--beta"),)
        if isinstance(beta, int | float)
        else tuple(check_number(b, "--beta") for b in beta)
    )
    if not betas or any(not (b >= 0 and math.isfinite(b)) for b in betas):  # also refuses NaN
        raise InputError(f"{list(betas)}: each beta must be a finite number >= 0", field="--beta")
    if len(set(betas)) != len(betas):
        raise InputError(f"{list(betas)} repeats a value", field="--beta")
    folders: dict[str, float] = {}
    for b in betas:  # each cell's bundle is named beta{b:g}
        if f"beta{b:g}" in folders:
            raise InputError(
                f"{folders[f'beta{b:g}']!r} and {b!r} would share one cell's folder beta{b:g}/", field="--beta"
            )
        folders[f"beta{b:g}"] = b
    settings = {f.name for f in dataclasses.fields(TrainConfig)} - {"total_timesteps", "beta"}  # given as steps, beta
    unknown = sorted(set(config) - settings)
    if unknown:
        raise InputError(
            f"is not a training setting (TrainConfig's fields: {', '.join(sorted(settings))})", field=unknown[0]
        )
    frozen = None if frozen_predictor is None else Path(frozen_predictor)
    if frozen is not None and config.get("population_copies"):
        raise InputError(
            "--population-copies feeds a co-learned predictor; a frozen one learns nothing from it",
            field="--population-copies",
        )
    overrides = dict(total_timesteps=steps, beta=max(betas), co_learn=frozen is None) | config
    return TrainSpec(
        config=config_for_suite(ctx, **overrides),
        seed=seed,
        num_seeds=seeds,
        checkpoint_every=checkpoint_every,
        frozen_predictor=frozen,
        betas=betas if len(betas) > 1 else (),
    )


def train(
    suite: SuiteLike,
    out: PathLike,
    *,
    resume: bool = False,
    devices: int | None = None,
    on_progress: Callable[[int, int, list], None] | None = None,
    **spec: Any,
) -> list[Path]:
    """Train predictor-policy pairs with EvA-RL (`evagate train`); returns the bundles written
    (the policy alone where the run keeps no predictor data, as A2C at beta 0 with
    `predictor_updates=0`: `TrainConfig.keeps_predictor_data`). `spec`: `training_spec`'s arguments
    (beta, possibly a sweep: one vmapped job with a bundle per cell; steps, seeds, seed,
    frozen_predictor, checkpoint_every and TrainConfig fields). A killed run continues with
    `resume=True`. `on_progress(updates_done, updates, metric_rows)`."""
    from evagate.train.driver import run_training

    ctx = suite_context(suite)
    plan = training_spec(ctx, **spec)
    return list(run_training(plan, ctx, Path(out), resume=resume, on_progress=on_progress, devices=devices))
