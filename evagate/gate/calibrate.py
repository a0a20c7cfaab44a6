"""Refresh a predictor's calibration (`evagate calibrate`): per held-out policy, its assessment
returns, its Monte Carlo J from fresh deployment rollouts, and the predictor's error on it.

The refreshed record replaces the one the bundle held (training's held-out policies, or a previous
refresh); a one-line summary of each replaced record stays in `calibration.history`, so the bundle
says what it was calibrated on before.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from evagate.bundle import Bundle, BundleMetadata, SuiteRef, with_calibration
from evagate.errors import CheckpointError, InputError, SuiteError
from evagate.evaluation.fit import calibration_entry, policy_record, predict_record
from evagate.evaluation.measure import SuiteContext, check_policy_fits, check_predictor_fits
from evagate.evaluation.records import CalibrationEntry
from evagate.gate.bounds import zeta_level
from evagate.gate.calibration_record import HELD_OUT, PROVENANCES, Calibration
from evagate.runtime.progress import advance
from evagate.runtime.provenance import utc_now
from evagate.suite import LoadedSuite

# Two rollouts per sampled deployment state are the fewest that let the return variance be
# subtracted from a squared error (evagate.gate.certify).
DEFAULT_ROLLOUTS_PER_STATE = 2


def _protocol_without_deployment_env(loaded: LoadedSuite) -> dict[str, Any]:
    protocol = {key: loaded.suite.model_dump(mode="json")[key] for key in ("deployment", "assessment")}
    protocol["assessment"]["env"] = loaded.suite.assessment_env
    del protocol["deployment"]["env"]
    return protocol


def check_transfer(predictor: Bundle, source: LoadedSuite, target: LoadedSuite) -> None:
    """A predictor fitted on suite `source` may be calibrated for `target` (its deployment on
    another system: sim-to-real) when the two suites differ in nothing but the deployment
    environment: same assessment environment, start states, horizons, discounts and M."""
    ref = predictor.metadata.suite
    if ref is None or ref.protocol_sha256 != source.protocol_sha256:
        raise CheckpointError(
            f"was not fitted on suite {source.path} (its protocol hash differs)",
            file=str(predictor.path),
            field="metadata.suite.protocol_sha256",
        )
    if source.suite.deployment.env == target.suite.deployment.env:
        raise SuiteError(
            f"deploys to {target.suite.deployment.env} like {source.path}: nothing to transfer "
            "(calibrate without --transfer-from)",
            file=str(target.path),
            field="deployment.env",
        )
    theirs, ours = _protocol_without_deployment_env(source), _protocol_without_deployment_env(target)
    for section in ("assessment", "deployment"):
        for key, value in ours[section].items():
            if key != "start_states" and theirs[section].get(key) != value:
                raise SuiteError(
                    f"differs from {source.path} ({theirs[section].get(key)!r}); a transfer changes "
                    "only the deployment environment",
                    file=str(target.path),
                    field=f"{section}.{key}",
                )
    same_states = source.start_states.keys() == target.start_states.keys() and all(
        np.array_equal(source.start_states[k], target.start_states[k]) for k in source.start_states
    )
    if not same_states:
        raise SuiteError(
            f"start states differ from {source.path}'s; a transfer changes only the deployment environment",
            file=str(target.path),
            field="assessment.start_states",
        )


def calibration_record(
    predictor: Bundle,
    policies: list[Bundle],
    ctx: SuiteContext,
    seed: int,
    episodes: int | None = None,
    transfer_from: LoadedSuite | None = None,
    rollouts_per_state: int = DEFAULT_ROLLOUTS_PER_STATE,
) -> list[CalibrationEntry]:
    """One calibration entry per policy (`evagate.evaluation.fit.calibration_entry`): `episodes` deployment
    start states (default: the suite's query_states), each rolled out `rollouts_per_state` times,
    give its Monte Carlo J and its de-biased squared error; J_hat is computed as the gate computes
    it, on an independent draw of query states. With
    `transfer_from` (the suite the predictor was fitted on), the predictor is calibrated for this
    suite's deployment environment instead (`check_transfer`)."""
    if transfer_from is None:
        check_predictor_fits(predictor, ctx)
    else:
        check_transfer(predictor, transfer_from, ctx.loaded)
    seen: dict[str, str] = {}
    in_fit = fitted_on(predictor)
    for bundle in policies:
        if bundle.sha256 in in_fit:
            raise InputError(
                "was one of the policies the predictor was fitted on: it is not held out",
                file=str(bundle.path),
                field="--policies",
            )
        check_policy_fits(bundle, ctx)
        if bundle.sha256 == predictor.sha256:
            raise InputError(
                "is the predictor's own pair: its policy is not held out from the predictor's fit",
                file=str(bundle.path),
                field="--policies",
            )
        if bundle.sha256 in seen:
            raise InputError(
                f"is the same policy as {seen[bundle.sha256]} (each policy counts once)",
                file=str(bundle.path),
                field="--policies",
            )
        seen[bundle.sha256] = str(bundle.path)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(policies))
    entries = []
    advance("calibration policies measured", 0, len(policies))
    for index, (bundle, key) in enumerate(zip(policies, keys, strict=False)):
        record = policy_record(bundle, ctx, key, episodes, rollouts_per_state)
        predicted, gate_predicted = predict_record(predictor.predictor, predictor.predictor_params, record)
        entries.append(calibration_entry(record, predicted, gate_predicted))
        advance("calibration policies measured", index + 1, len(policies))
    return entries


def fitted_on(predictor: Bundle) -> set[str]:
    """Hashes of the policies a predictor was fitted on (recorded by evagate fit)."""
    training = predictor.metadata.training or {}
    return set(training.get("fitted_on", []))  # validated on load (bundle.TrainingRecord)


def zoo_calibration_record(predictor: Bundle, folder: Path, ctx: SuiteContext) -> list[CalibrationEntry]:
    """One calibration entry per member of the zoo's calibration split, from its stored
    measurement (no rollouts). Refuses a zoo measured with another suite protocol, and members the
    predictor was fitted on."""
    from evagate.population.manifest import check_zoo_fits, member_record, read_manifest

    check_predictor_fits(predictor, ctx)
    manifest = read_manifest(folder)
    check_zoo_fits(manifest, ctx, folder)
    names = manifest.names("calibration")
    if not names:
        raise InputError("has no calibration members", file=str(folder), field="members")
    seen = fitted_on(predictor)
    entries = []
    for index, name in enumerate(names):
        advance("zoo calibration members predicted", index, len(names))
        record = member_record(folder, manifest, name)
        if record.sha256 in seen:
            raise InputError(
                "was in the predictor's fit: it cannot calibrate it", file=record.checkpoint, field="split"
            )
        predicted, gate_predicted = predict_record(predictor.predictor, predictor.predictor_params, record)
        entries.append(calibration_entry(record, predicted, gate_predicted))
    return entries


def refreshed_metadata(
    predictor: Bundle,
    entries: list[CalibrationEntry],
    ctx: SuiteContext,
    seed: int,
    append: bool = False,
    transfer_from: LoadedSuite | None = None,
    provenance: str = HELD_OUT,
    source: str = "",
) -> BundleMetadata:
    """The predictor's metadata with `entries` as its calibration (after the old ones if `append`),
    of `provenance` (calibration_record.PROVENANCES; `source` says where the policies came from, e.g. a zoo
    file). After a transfer, the bundle is tied to this suite, and its history says where it came from."""
    if provenance not in PROVENANCES:
        raise InputError(f"unknown provenance {provenance!r}", field="provenance")
    old = predictor.metadata.calibration or {}
    old_entries = old.get("policies", [])
    if append and transfer_from is not None:
        raise InputError(
            "cannot keep calibration measured on another deployment environment (drop --append)", field="--append"
        )
    previous = Calibration.from_metadata(old, str(predictor.path)) if old_entries else None
    if append and previous is not None and (old.get("method") != HELD_OUT or previous.provenance != provenance):
        raise InputError(
            f"holds '{previous.provenance}' calibration, which cannot be mixed with {provenance} policies "
            "(refresh without --append)",
            file=str(predictor.path),
            field="metadata.calibration.provenance",
        )
    if append:
        known = {entry.get("sha256") for entry in old_entries if entry.get("sha256")}
        for entry in entries:
            if entry.sha256 in known:
                raise InputError(
                    "is already in the predictor's calibration record (each policy counts once)",
                    file=entry.checkpoint,
                    field="--policies",
                )
    history = list(old.get("history", []))
    if previous is not None and not append:
        zeta = previous.zeta_bounds(ctx.loaded.suite.gate.confidence)[ctx.loaded.suite.gate.zeta_bound]
        # No timestamp: the history is in the hashed metadata, and the same calibration must give
        # the same bundle (its pin) whenever it is run.
        history.append(
            {
                "method": previous.method,
                "provenance": previous.provenance,
                "policies": previous.policies,
                "zeta": zeta if np.isfinite(zeta) else None,
                "zeta_level": zeta_level(ctx.loaded.suite.gate.confidence),
                "note": old.get("note", ""),
            }
        )
    suite = None
    if transfer_from is not None:
        loaded = ctx.loaded
        history.append(
            {
                "transferred": utc_now(),
                "from_suite": transfer_from.suite.name,
                "from_sha256": transfer_from.sha256,
                "from_deployment": transfer_from.suite.deployment.env,
                "to_suite": loaded.suite.name,
                "to_deployment": loaded.suite.deployment.env,
            }
        )
        suite = SuiteRef(name=loaded.suite.name, sha256=loaded.sha256, protocol_sha256=loaded.protocol_sha256)
    policies = (old_entries if append else []) + [entry.to_json() for entry in entries]
    where = f" in {ctx.deployment.env_id}" if transfer_from is not None else ""
    what = f"{len(entries)} {provenance} policies" + (f" from {source}" if source else "")
    calibration = {
        "method": HELD_OUT,
        "provenance": provenance,
        "note": (
            f"refreshed by evagate calibrate (seed {seed}): {what}, fresh deployment rollouts of each{where}"
            + (f", after {len(old_entries)} earlier ones" if append and old_entries else "")
        ),
        "policies": policies,
        "history": history,
    }
    return with_calibration(predictor.metadata, calibration, suite)
