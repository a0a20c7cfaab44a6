"""Fit a predictor on existing policies (`evagate fit`): their assessment returns -> their
deployment values, e.g. a zoo of past releases. Here: the linear predictor of Eq. 51."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle, BundleMetadata, SuiteRef, make_metadata
from evagate.errors import InputError, RuntimeFailure
from evagate.evaluation.measure import (
    SuiteContext,
    check_policy_fits,
    measure_behaviour,
    measure_deployment_repeats,
    measure_fingerprint,
    measure_queries,
)
from evagate.evaluation.records import CalibrationEntry, PolicyRecord
from evagate.nets.predictor import LinearPredictor, fit_linear, predicted_values_fn, uses_fingerprint

IN_SAMPLE = "in-sample"
IN_SAMPLE_NOTE = (
    "squared errors measured on the fitting policies themselves, not on held-out policies: "
    "the bound is optimistic for candidates unlike them"
)


def policy_record(
    bundle: Bundle, ctx: SuiteContext, key: jax.Array, episodes: int | None = None, rollouts_per_state: int = 1
) -> PolicyRecord:
    """One policy's assessment behaviour, action fingerprint, and deployment sample: `episodes`
    start states s_D ~ mu_D (default: the suite's query_states), each rolled out
    `rollouts_per_state` times, for fitting or calibration; and an independent draw of the suite's
    query states, on which J_hat is computed as `assess` computes it."""
    behaviour_key, deploy_key, query_key = jax.random.split(key, 3)
    behaviour = measure_behaviour(bundle, ctx, behaviour_key)
    states = episodes or ctx.loaded.suite.deployment.query_states
    sample = measure_deployment_repeats(bundle, ctx, deploy_key, states, rollouts_per_state)
    gate_query_obs, _ = measure_queries(ctx, query_key)
    return PolicyRecord(
        checkpoint=str(bundle.path),
        sha256=bundle.sha256,
        assessment_returns=np.asarray(behaviour.mean_returns, np.float64),
        fingerprint=measure_fingerprint(bundle, behaviour.start_obs),
        start_obs=behaviour.start_obs,
        query_obs=sample.query_obs,
        gate_query_obs=gate_query_obs,
        deployment_returns=sample.returns,
    )


def calibration_entry(
    record: PolicyRecord, predicted: np.ndarray, gate_predicted: np.ndarray | None = None
) -> CalibrationEntry:
    """The calibration entry of one policy, from its deployment returns `[S, R]` and the
    predictions V_hat at their start states `[S]`.

    - squared_error: mean over rollouts of (g(h_D) - V_hat(s_D))^2, the Monte Carlo version of
      zeta^2 (Definition 1) plus the return variance.
    - debiased_squared_error (R >= 2): mean over states of (mean g - V_hat)^2 - S_s^2 / R, which
      estimates zeta^2 itself without bias; it may be negative for a near-exact predictor.
    - gate_j_hat: the mean of `gate_predicted`, V_hat on an independent draw of query states, as
      the gate computes J_hat.

    Raises `RuntimeFailure` when a prediction is not finite (a diverged predictor)."""
    returns = np.asarray(record.deployment_returns, dtype=np.float64)
    predicted = np.asarray(predicted, dtype=np.float64).reshape(-1)
    repeats = returns.shape[1]
    per_state = record.state_values
    if not (np.all(np.isfinite(predicted)) and (gate_predicted is None or np.all(np.isfinite(gate_predicted)))):
        raise RuntimeFailure("the predictor's values are not finite (it diverged)", file=record.checkpoint)
    debiased = None
    if repeats >= 2:
        variance = returns.var(axis=1, ddof=1)
        debiased = float(np.mean((per_state - predicted) ** 2 - variance / repeats))
    return CalibrationEntry(
        # By name: the record goes into the bundle's hashed metadata, which must not depend on the
        # folder the command was run from (the sha256 says which policy it is).
        checkpoint=Path(record.checkpoint).name,
        sha256=record.sha256,
        assessment_returns=[float(x) for x in record.assessment_returns],
        value=float(per_state.mean()),
        value_se=record.value_se,
        predicted=float(np.mean(predicted)),
        squared_error=float(np.mean((returns - predicted[:, None]) ** 2)),
        rollouts_per_state=int(repeats),
        debiased_squared_error=debiased,
        gate_j_hat=None if gate_predicted is None else float(np.mean(gate_predicted)),
        fingerprint=None if record.fingerprint is None else np.asarray(record.fingerprint, np.float64).tolist(),
        episodes=record.episodes,
    )


def predict_record(predictor: Any, params: Any, record: PolicyRecord) -> tuple[np.ndarray, np.ndarray]:
    """V_hat of one policy record at its deployment states `[S]` and at its gate query states `[N]`."""
    predict = predicted_values_fn(predictor)
    start_obs = jnp.asarray(record.start_obs, jnp.float32)
    xi = jnp.asarray(record.assessment_returns, jnp.float32)
    extra: tuple[jax.Array, ...] = ()
    if uses_fingerprint(predictor):
        extra = (jnp.asarray(required_fingerprint(record, "which this white-box predictor reads"), jnp.float32),)
    on_deployment = predict(params, start_obs, xi, jnp.asarray(record.query_obs, jnp.float32), *extra)
    on_queries = predict(params, start_obs, xi, jnp.asarray(record.gate_query_obs, jnp.float32), *extra)
    return np.asarray(on_deployment, np.float64), np.asarray(on_queries, np.float64)


def required_fingerprint(record: PolicyRecord, why: str) -> np.ndarray:
    if record.fingerprint is None:
        raise InputError(f"has no action fingerprint, {why}", file=record.checkpoint, field="fingerprint")
    return record.fingerprint


def fit_linear_predictor(
    policies: list[Bundle], ctx: SuiteContext, seed: int, intercept: bool = False
) -> tuple[BundleMetadata, dict[str, Any]]:
    """Metadata and parameters of a linear predictor fitted on `policies` (Eq. 51-53)."""
    for bundle in policies:
        check_policy_fits(bundle, ctx)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(policies))
    records = [policy_record(bundle, ctx, key) for bundle, key in zip(policies, keys, strict=False)]
    returns = jnp.asarray([r.assessment_returns for r in records])
    values = jnp.asarray([r.value for r in records])
    predictor = LinearPredictor(num_states=ctx.k, intercept=intercept)
    params = jax.device_get(fit_linear(returns, values, intercept))
    training = {
        "method": "minimum-norm least squares (Eq. 51)",
        "intercept": intercept,
        "seed": seed,
        "fitted_on": [r.sha256 for r in records],
    }
    return _predictor_metadata(predictor, params, records, ctx, training), params


def _predictor_metadata(
    predictor: Any, params: Any, records: list[PolicyRecord], ctx: SuiteContext, training: dict[str, Any]
) -> BundleMetadata:
    entries = [calibration_entry(r, *predict_record(predictor, params, r)) for r in records]
    loaded = ctx.loaded
    return make_metadata(
        bundle_kind="predictor",
        env={"deployment": ctx.deployment.env_id, "assessment": ctx.assessment.env_id},
        observation_shape=ctx.deployment.observation_shape,
        action_space=ctx.deployment.action_space,
        predictor=predictor,
        predictor_params=params,
        suite=SuiteRef(name=loaded.suite.name, sha256=loaded.sha256, protocol_sha256=loaded.protocol_sha256),
        training=training,
        calibration={"method": IN_SAMPLE, "provenance": IN_SAMPLE, "note": IN_SAMPLE_NOTE, "policies": entries},
    )


RIDGE_GRID = (0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)


def ridge_fit(features: np.ndarray, values: np.ndarray, ridge: float) -> tuple[float, np.ndarray]:
    """b, w minimising sum (y - b - w.x)^2 + ridge n |w * scale|^2 on features `[n, d]`: the penalty
    acts on standardized features, and b is not penalized. A constant feature gets weight 0."""
    x, y = np.asarray(features, np.float64), np.asarray(values, np.float64)
    mean, scale = x.mean(axis=0), x.std(axis=0)
    live = scale > 1e-12
    z = np.zeros_like(x)
    z[:, live] = (x[:, live] - mean[live]) / scale[live]
    n, d = z.shape
    gram = z.T @ z + ridge * n * np.eye(d)
    theta = np.linalg.lstsq(gram, z.T @ (y - y.mean()), rcond=None)[0]  # minimum norm where gram is singular
    w = np.where(live, theta / np.where(live, scale, 1.0), 0.0)
    return float(y.mean() - w @ mean), w


def group_folds(groups: list[str], folds: int = 5) -> np.ndarray:
    """A cross-validation fold per member `[n]`: whole groups (training runs) to a fold, dealt
    round-robin over the sorted group names, so no group is in both a fold's fit and its test."""
    names = sorted(set(groups))
    fold_of = {g: i % min(folds, len(names)) for i, g in enumerate(names)}
    return np.asarray([fold_of[g] for g in groups])


def grouped_cv_ridge(
    features: np.ndarray, values: np.ndarray, groups: list[str], folds: int = 5
) -> tuple[float, float]:
    """The ridge of RIDGE_GRID with the least squared error over group folds (no group in both a
    fold's fit and its test). -> (ridge, its cross-validated mean squared error)."""
    labels = group_folds(groups, folds)
    best = (RIDGE_GRID[-1], np.inf)
    for ridge in RIDGE_GRID:
        errors = []
        for fold in np.unique(labels):
            train, test = labels != fold, labels == fold
            if train.sum() < 2:
                continue
            b, w = ridge_fit(features[train], values[train], ridge)
            errors.extend((values[test] - b - features[test] @ w) ** 2)
        mse = float(np.mean(errors)) if errors else np.inf
        if mse < best[1] - 1e-12:
            best = (ridge, mse)
    return best


def record_features(record: PolicyRecord, fingerprint: bool) -> np.ndarray:
    returns = np.asarray(record.assessment_returns, np.float64)
    if not fingerprint:
        return returns
    prints = required_fingerprint(record, "as its policy kind exposes no action distribution")
    return np.concatenate([returns, np.asarray(prints, np.float64).reshape(-1)])


def fit_zoo_predictor(
    records: list[PolicyRecord], groups: list[str], ctx: SuiteContext, fingerprint: bool, source: str
) -> tuple[BundleMetadata, dict[str, Any]]:
    """A linear predictor (with the action fingerprint as a white-box input if `fingerprint`) fitted
    on a zoo's fit members by ridge regression of their Monte Carlo J, the ridge chosen by
    cross-validation over their groups (training runs)."""
    features = np.stack([record_features(r, fingerprint) for r in records])
    values = np.asarray([r.value for r in records], np.float64)
    ridge, cv_mse = grouped_cv_ridge(features, values, groups)
    b, w = ridge_fit(features, values, ridge)
    k = ctx.k
    size = features.shape[1] - k
    predictor = LinearPredictor(num_states=k, intercept=True, fingerprint_size=size)
    params = {"b": np.float32(b), "w": w[:k].astype(np.float32)}
    if size:
        params["v"] = w[k:].astype(np.float32)
    training = {
        "method": "ridge regression of Monte Carlo J on "
        + ("assessment returns and action fingerprints" if fingerprint else "assessment returns"),
        "ridge": ridge,
        "cv_mse": cv_mse,
        "cv": "5 folds over training-run groups",
        "zoo": source,
        "fit_policies": len(records),
        "fitted_on": [r.sha256 for r in records],
    }
    return _predictor_metadata(predictor, params, records, ctx, training), params


def fit_zoo_transformer(
    records: list[PolicyRecord],
    ctx: SuiteContext,
    seed: int,
    steps: int = 3000,
    batch: int = 256,
    lr: float = 1e-3,
    source: str = "",
) -> tuple[BundleMetadata, dict[str, Any]]:
    """The appendix-B transformer (black-box: returns only) fitted on a zoo's (Xi_A, s_D, g(h_D))
    triples: `steps` Adam steps on batches of (member, deployment state) pairs drawn uniformly, the
    target being the state's mean return over its R rollouts (Eq. 44's regression)."""
    import optax

    from evagate.nets.predictor import TransformerPredictor

    predictor = TransformerPredictor(num_states=ctx.k, observation_shape=ctx.deployment.observation_shape)
    start_obs = jnp.asarray(np.stack([r.start_obs for r in records]), jnp.float32)  # [P, k, obs]
    xi = jnp.asarray(np.stack([r.assessment_returns for r in records]), jnp.float32)  # [P, k]
    query = jnp.asarray(np.stack([r.query_obs for r in records]), jnp.float32)  # [P, S, obs]
    state_means = np.stack([r.state_values for r in records])
    targets = jnp.asarray(state_means, jnp.float32)  # [P, S]
    members, states = targets.shape
    init_key, key = jax.random.split(jax.random.PRNGKey(seed))
    params = predictor.init(init_key)
    tx = optax.adam(lr)

    def loss_fn(p, i, s):
        values = predictor.batch_values(p, start_obs[i], xi[i], query[i, s])
        return jnp.mean((values - targets[i, s]) ** 2)

    @jax.jit
    def run(carry, keys):
        def step(carry, step_key):
            p, opt = carry
            ik, sk = jax.random.split(step_key)
            i = jax.random.randint(ik, (batch,), 0, members)
            s = jax.random.randint(sk, (batch,), 0, states)
            loss, grads = jax.value_and_grad(loss_fn)(p, i, s)
            updates, opt = tx.update(grads, opt, p)
            return (optax.apply_updates(p, updates), opt), loss

        return jax.lax.scan(step, carry, keys)

    (params, _), losses = run((params, tx.init(params)), jax.random.split(key, steps))
    params = jax.device_get(params)
    training = {
        "method": "appendix-B transformer regressed on zoo members' (Xi_A, s_D, mean g) triples",
        "steps": steps,
        "batch": batch,
        "lr": lr,
        "seed": seed,
        "zoo": source,
        "final_loss": float(np.mean(np.asarray(losses)[-100:])),
        "fit_policies": len(records),
        "fitted_on": [r.sha256 for r in records],
    }
    return _predictor_metadata(predictor, params, records, ctx, training), params


NEIGHBOUR_GRID = (1, 3, 5, 8, 12)


def neighbour_params(features: np.ndarray, values: np.ndarray) -> dict[str, np.ndarray]:
    scale = features.std(axis=0)
    return {
        "features": features.astype(np.float32),
        "values": values.astype(np.float32),
        "mean": features.mean(axis=0).astype(np.float32),
        "scale": np.where(scale > 1e-9, scale, 1.0).astype(np.float32),
    }


def _neighbour_predictions(fitted: np.ndarray, values: np.ndarray, queries: np.ndarray, neighbours: int) -> np.ndarray:
    params = neighbour_params(fitted, values)
    z = (fitted - params["mean"]) / params["scale"]
    q = (queries - params["mean"]) / params["scale"]
    distances = ((q[:, None, :] - z[None]) ** 2).mean(axis=-1)
    nearest = np.argsort(distances, axis=1, kind="stable")[:, :neighbours]
    return values[nearest].mean(axis=1)


def grouped_cv_neighbours(features: np.ndarray, values: np.ndarray, groups: list[str]) -> dict[int, float]:
    """The cross-validated squared error over group folds of each number of neighbours in
    NEIGHBOUR_GRID that every fold's fit can supply. -> {neighbours: mean squared error}"""
    labels = group_folds(groups)
    scores = {}
    for neighbours in NEIGHBOUR_GRID:
        errors = []
        for fold in np.unique(labels):
            train, test = labels != fold, labels == fold
            if train.sum() < neighbours:
                continue
            errors.extend(
                (_neighbour_predictions(features[train], values[train], features[test], neighbours) - values[test]) ** 2
            )
        if errors:
            scores[neighbours] = float(np.mean(errors))
    return scores


def fit_zoo_neighbours(
    records: list[PolicyRecord], groups: list[str], ctx: SuiteContext, fingerprint: bool, source: str
) -> tuple[BundleMetadata, dict[str, Any]]:
    """The neighbours predictor on a zoo's fit members, the number of neighbours chosen by
    cross-validation over their groups (training runs)."""
    from evagate.nets.predictor import NeighboursPredictor

    k = ctx.k
    why = "as its policy kind exposes no action distribution"
    size = int(np.size(required_fingerprint(records[0], why))) if fingerprint else 0
    kind = "moments" if ctx.deployment.action_space.kind == "continuous" else "probabilities"
    template = NeighboursPredictor(num_states=k, fingerprint_size=size, fingerprint_kind=kind)
    features = np.stack(
        [
            np.asarray(
                template.features(
                    jnp.asarray(r.assessment_returns, jnp.float32),
                    None if not size else jnp.asarray(r.fingerprint, jnp.float32),
                )
            )
            for r in records
        ]
    ).astype(np.float64)
    values = np.asarray([r.value for r in records], np.float64)
    scores = {str(n): mse for n, mse in grouped_cv_neighbours(features, values, groups).items()}  # JSON keys
    neighbours = int(min(scores, key=lambda n: (scores[n], int(n)))) if scores else 1
    predictor = NeighboursPredictor(
        num_states=k, neighbours=min(neighbours, len(records)), fingerprint_size=size, fingerprint_kind=kind
    )
    params = neighbour_params(features, values)
    training = {
        "method": "mean J of the nearest fitted policies in standardized behaviour features ("
        + ("assessment returns and action-fingerprint statistics" if size else "assessment returns")
        + ")",
        "neighbours": predictor.neighbours,
        "cv_mse": scores,
        "cv": "5 folds over training-run groups",
        "zoo": source,
        "fit_policies": len(records),
        "fitted_on": [r.sha256 for r in records],
    }
    return _predictor_metadata(predictor, params, records, ctx, training), params
