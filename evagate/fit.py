"""Fit a predictor on existing policies (`evagate fit`): their assessment returns -> their
deployment values, e.g. a zoo of past releases. Here: the linear predictor of Eq. 51."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle, BundleMetadata, SuiteRef, make_metadata
from evagate.measure import SuiteContext, check_policy_fits, measure_behaviour, measure_deployment
from evagate.predictor import LinearPredictor, fit_linear, predicted_values

IN_SAMPLE = "in-sample"
IN_SAMPLE_NOTE = (
    "squared errors measured on the fitting policies themselves, not on held-out policies: "
    "the bound is optimistic for candidates unlike them"
)


def policy_record(bundle: Bundle, ctx: SuiteContext, key: jax.Array, episodes: int | None = None) -> dict[str, Any]:
    """One policy's assessment returns `[k]` and deployment sample of `episodes` rollouts (default:
    the suite's query_states), for fitting or calibration."""
    behaviour_key, deploy_key = jax.random.split(key)
    behaviour = measure_behaviour(bundle, ctx, behaviour_key)
    sample = measure_deployment(bundle, ctx, deploy_key, episodes or ctx.loaded.suite.deployment.query_states)
    return {
        "checkpoint": str(bundle.path),
        "sha256": bundle.sha256,
        "assessment_returns": behaviour.mean_returns.tolist(),
        "start_obs": behaviour.start_obs,
        "query_obs": sample.query_obs,
        "deployment_returns": sample.returns,
        "value": sample.value,
    }


def calibration_entry(record: dict[str, Any], predicted: np.ndarray) -> dict[str, Any]:
    """The JSON calibration entry of one policy. Its squared error is the Monte Carlo version of
    zeta^2 (Definition 1): mean over s_D of (g(h_D) - V_hat(s_D))^2, which includes the return
    variance and so errs on the conservative side."""
    squared = float(np.mean((record["deployment_returns"] - predicted) ** 2))
    return {
        "checkpoint": record["checkpoint"],
        "sha256": record["sha256"],
        "assessment_returns": record["assessment_returns"],
        "value": record["value"],
        "predicted": float(np.mean(predicted)),
        "squared_error": squared,
    }


def fit_linear_predictor(
    policies: list[Bundle], ctx: SuiteContext, seed: int, intercept: bool = False
) -> tuple[BundleMetadata, dict[str, Any]]:
    """Metadata and parameters of a linear predictor fitted on `policies` (Eq. 51-53)."""
    for bundle in policies:
        check_policy_fits(bundle, ctx)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(policies))
    records = [policy_record(bundle, ctx, key) for bundle, key in zip(policies, keys)]
    returns = jnp.asarray([r["assessment_returns"] for r in records])
    values = jnp.asarray([r["value"] for r in records])
    predictor = LinearPredictor(num_states=ctx.k, intercept=intercept)
    params = jax.device_get(fit_linear(returns, values, intercept))
    entries = [
        calibration_entry(
            r,
            np.asarray(
                predicted_values(predictor, params, r["start_obs"], jnp.asarray(r["assessment_returns"]), r["query_obs"])
            ),
        )
        for r in records
    ]
    loaded = ctx.loaded
    metadata = make_metadata(
        bundle_kind="predictor",
        env={"deployment": ctx.deployment.env_id, "assessment": ctx.assessment.env_id},
        observation_shape=ctx.deployment.observation_shape,
        action_space=ctx.deployment.action_space,
        predictor=predictor,
        predictor_params=params,
        suite=SuiteRef(name=loaded.suite.name, sha256=loaded.sha256, protocol_sha256=loaded.protocol_sha256),
        training={"method": "minimum-norm least squares (Eq. 51)", "intercept": intercept, "seed": seed},
        calibration={"method": IN_SAMPLE, "note": IN_SAMPLE_NOTE, "policies": entries},
    )
    return metadata, params
