"""Refresh a predictor's calibration (`evagate calibrate`): per held-out policy, its assessment
returns, its Monte Carlo J from fresh deployment rollouts, and the predictor's error on it.

The refreshed record replaces the one the bundle held (training's held-out policies, or a previous
refresh); a one-line summary of each replaced record stays in `calibration.history`, so the bundle
says what it was calibrated on before.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle, BundleMetadata, SuiteRef, with_calibration
from evagate.certify import Calibration, error_bound
from evagate.errors import CheckpointError, InputError, SuiteError
from evagate.fit import calibration_entry, policy_record
from evagate.measure import SuiteContext, check_policy_fits, check_predictor_fits
from evagate.predictor import predicted_values_fn
from evagate.provenance import utc_now
from evagate.suite import LoadedSuite

HELD_OUT = "held-out"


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
        raise CheckpointError(f"was not fitted on suite {source.path} (its protocol hash differs)",
                              file=str(predictor.path), field="metadata.suite.protocol_sha256")
    if source.suite.deployment.env == target.suite.deployment.env:
        raise SuiteError(f"deploys to {target.suite.deployment.env} like {source.path}: nothing to transfer "
                         "(calibrate without --transfer-from)", file=str(target.path), field="deployment.env")
    theirs, ours = _protocol_without_deployment_env(source), _protocol_without_deployment_env(target)
    for section in ("assessment", "deployment"):
        for key, value in ours[section].items():
            if key != "start_states" and theirs[section].get(key) != value:
                raise SuiteError(f"differs from {source.path} ({theirs[section].get(key)!r}); a transfer changes "
                                 "only the deployment environment", file=str(target.path), field=f"{section}.{key}")
    same_states = (source.start_states.keys() == target.start_states.keys()
                   and all(np.array_equal(source.start_states[k], target.start_states[k]) for k in source.start_states))
    if not same_states:
        raise SuiteError(f"start states differ from {source.path}'s; a transfer changes only the deployment "
                         "environment", file=str(target.path), field="assessment.start_states")


def calibration_record(predictor: Bundle, policies: list[Bundle], ctx: SuiteContext, seed: int,
                       episodes: int | None = None, transfer_from: LoadedSuite | None = None) -> list[dict[str, Any]]:
    """One calibration entry per policy: `episodes` deployment rollouts (default: the suite's
    query_states) give both its Monte Carlo J and the query states its J_hat averages over. With
    `transfer_from` (the suite the predictor was fitted on), the predictor is calibrated for this
    suite's deployment environment instead (`check_transfer`)."""
    if transfer_from is None:
        check_predictor_fits(predictor, ctx)
    else:
        check_transfer(predictor, transfer_from, ctx.loaded)
    seen: dict[str, str] = {}
    for bundle in policies:
        check_policy_fits(bundle, ctx)
        if bundle.sha256 == predictor.sha256:
            raise InputError("is the predictor's own pair: its policy is not held out from the predictor's fit",
                             file=str(bundle.path), field="--policies")
        if bundle.sha256 in seen:
            raise InputError(f"is the same policy as {seen[bundle.sha256]} (each policy counts once)",
                             file=str(bundle.path), field="--policies")
        seen[bundle.sha256] = str(bundle.path)
    predict = predicted_values_fn(predictor.predictor)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(policies))
    entries = []
    for bundle, key in zip(policies, keys):
        record = policy_record(bundle, ctx, key, episodes)
        predicted = np.asarray(predict(predictor.predictor_params, jnp.asarray(record["start_obs"], jnp.float32),
                                       jnp.asarray(record["assessment_returns"], jnp.float32),
                                       jnp.asarray(record["query_obs"], jnp.float32)), dtype=np.float64)
        entries.append({**calibration_entry(record, predicted), "episodes": int(len(record["deployment_returns"]))})
    return entries


def refreshed_metadata(predictor: Bundle, entries: list[dict[str, Any]], ctx: SuiteContext, seed: int,
                       append: bool = False, transfer_from: LoadedSuite | None = None) -> BundleMetadata:
    """The predictor's metadata with `entries` as its calibration (after the old ones if `append`).
    After a transfer, the bundle is tied to this suite, and its history says where it came from."""
    old = predictor.metadata.calibration or {}
    old_entries = old.get("policies", [])
    if append and transfer_from is not None:
        raise InputError("cannot keep calibration measured on another deployment environment (drop --append)",
                         field="--append")
    if append and old_entries and old.get("method") != HELD_OUT:
        raise InputError(f"holds '{old.get('method')}' calibration, which cannot be mixed with held-out policies "
                         "(refresh without --append)", file=str(predictor.path), field="metadata.calibration.method")
    history = list(old.get("history", []))
    if old_entries and not append:
        summary = Calibration.from_metadata(old)
        bound = error_bound(summary.squared_errors, ctx.loaded.suite.gate.confidence, summary.method)
        history.append({"replaced": utc_now(), "method": summary.method, "policies": summary.policies,
                        "zeta": bound.zeta if np.isfinite(bound.zeta) else None, "note": old.get("note", "")})
    suite = None
    if transfer_from is not None:
        loaded = ctx.loaded
        history.append({"transferred": utc_now(), "from_suite": transfer_from.suite.name,
                        "from_sha256": transfer_from.sha256, "from_deployment": transfer_from.suite.deployment.env,
                        "to_suite": loaded.suite.name, "to_deployment": loaded.suite.deployment.env})
        suite = SuiteRef(name=loaded.suite.name, sha256=loaded.sha256, protocol_sha256=loaded.protocol_sha256)
    policies = (old_entries if append else []) + entries
    where = f" in {ctx.deployment.env_id}" if transfer_from is not None else ""
    calibration = {
        "method": HELD_OUT,
        "note": (f"refreshed by evagate calibrate (seed {seed}): {len(entries)} held-out policies, fresh deployment "
                 f"rollouts of each{where}" + (f", after {len(old_entries)} earlier ones" if append and old_entries else "")),
        "policies": policies,
        "history": history,
    }
    return with_calibration(predictor.metadata, calibration, suite)
