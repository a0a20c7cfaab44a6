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

from evagate.bundle import Bundle, BundleMetadata, with_calibration
from evagate.certify import Calibration, error_bound
from evagate.errors import InputError
from evagate.fit import calibration_entry, policy_record
from evagate.measure import SuiteContext, check_policy_fits, check_predictor_fits
from evagate.predictor import predicted_values_fn
from evagate.provenance import utc_now

HELD_OUT = "held-out"


def calibration_record(predictor: Bundle, policies: list[Bundle], ctx: SuiteContext, seed: int,
                       episodes: int | None = None) -> list[dict[str, Any]]:
    """One calibration entry per policy: `episodes` deployment rollouts (default: the suite's
    query_states) give both its Monte Carlo J and the query states its J_hat averages over."""
    check_predictor_fits(predictor, ctx)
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
                       append: bool = False) -> BundleMetadata:
    """The predictor's metadata with `entries` as its calibration (after the old ones if `append`)."""
    old = predictor.metadata.calibration or {}
    old_entries = old.get("policies", [])
    if append and old_entries and old.get("method") != HELD_OUT:
        raise InputError(f"holds '{old.get('method')}' calibration, which cannot be mixed with held-out policies "
                         "(refresh without --append)", file=str(predictor.path), field="metadata.calibration.method")
    history = list(old.get("history", []))
    if old_entries and not append:
        summary = Calibration.from_metadata(old)
        bound = error_bound(summary.squared_errors, ctx.loaded.suite.gate.confidence, summary.method)
        history.append({"replaced": utc_now(), "method": summary.method, "policies": summary.policies,
                        "zeta": bound.zeta if np.isfinite(bound.zeta) else None, "note": old.get("note", "")})
    policies = (old_entries if append else []) + entries
    calibration = {
        "method": HELD_OUT,
        "note": (f"refreshed by evagate calibrate (seed {seed}): {len(entries)} held-out policies, fresh deployment "
                 f"rollouts of each" + (f", after {len(old_entries)} earlier ones" if append and old_entries else "")),
        "policies": policies,
        "history": history,
    }
    return with_calibration(predictor.metadata, calibration)
