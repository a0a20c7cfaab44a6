"""What a finished training run writes: one bundle per seed (policy, predictor and the in-run
calibration record from the held-out policies), the learning curves and a sweep's summary."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import (
    SuiteRef,
    make_metadata,
    save_bundle,
)
from evagate.evaluation.fit import calibration_entry
from evagate.evaluation.measure import SuiteContext
from evagate.evaluation.records import CalibrationEntry, PolicyRecord
from evagate.nets.predictor import predicted_values_fn
from evagate.runtime.atomic import hidden_sibling
from evagate.train.config import TrainSpec, pairing_lag_updates
from evagate.train.eva_a2c import TrainFns
from evagate.train.state import RunnerState


def sweep_summary(rows: list[dict[str, Any]], spec: TrainSpec, suite_name: str, last: int = 20) -> str:
    """A Markdown table of a sweep: per beta, the final return and predictor MAE (each seed's mean
    over its last `last` updates), mean ± standard error over seeds."""

    def stat(values: list[float]) -> str:
        mean = float(np.mean(values))
        se = float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
        return f"{mean:.3f} ± {se:.3f}" if np.isfinite(se) else f"{mean:.3f}"

    lines = [
        f"# Sweep on suite '{suite_name}': {spec.config.total_timesteps:,} steps per cell, seeds "
        f"{spec.seeds[0]}..{spec.seeds[-1]}",
        "",
        f"Final return and predictor MAE: each seed's mean over its last {last} updates, then mean ± standard "
        "error over seeds.",
        "",
        "| beta | seeds | final return | predictor MAE | bundles |",
        "| --- | --- | --- | --- | --- |",
    ]
    for beta in spec.betas:
        per_seed = {seed: [r for r in rows if r.get("beta") == beta and r["seed"] == seed] for seed in spec.seeds}
        returns = [float(np.mean([r["episodic_return"] for r in mine[-last:]])) for mine in per_seed.values()]
        maes = [float(np.mean([r["predictor_mae"] for r in mine[-last:]])) for mine in per_seed.values()]
        lines.append(f"| {beta:g} | {len(per_seed)} | {stat(returns)} | {stat(maes)} | `beta{beta:g}/seed-*.ckpt` |")
    return "\n".join(lines) + "\n"


def calibration_entries(
    fns: TrainFns, state: RunnerState, label: str, gate_queries: Callable[[int], np.ndarray] | None = None
) -> list[CalibrationEntry]:
    """Per held-out policy: its Xi_A, its Monte Carlo value, and the final predictor's error on it;
    with `gate_queries(policy index) -> query_obs [N, obs]`, also J_hat as the gate computes it, on
    an independent draw of query states per policy.

    The calibration buffer holds episodes, each paired with one held-out policy; a policy's record
    gathers its episodes from every slot. Only policies whose paired episodes have all ended count
    (with "centre" pairing, the newest ones' are still running), the newest `calibration_policies`."""
    calib = jax.device_get(state.calibration)
    config = fns.config
    last_complete = int(state.update) - 1 - pairing_lag_updates(config)
    k = calib.assess_returns.shape[-1]
    policy = calib.policy_index.reshape(-1)
    valid = calib.valid.reshape(-1)
    query_obs = calib.query_obs.reshape((policy.shape[0], *calib.query_obs.shape[2:]))
    returns_all, xi_all = calib.returns.reshape(-1), calib.assess_returns.reshape((-1, k))
    entries = []
    predict = predicted_values_fn(fns.predictor)
    complete = np.unique(policy[valid & (policy <= last_complete)])[-config.calibration_policies :]
    for index in complete:
        mine = valid & (policy == index)
        returns = returns_all[mine]
        xi = xi_all[mine][0]  # one policy, one Xi_A
        predicted = np.asarray(
            predict(state.predictor_params, fns.start_obs, jnp.asarray(xi), jnp.asarray(query_obs[mine]))
        )
        gate_predicted = None
        gate_obs = np.zeros((0, *query_obs.shape[1:]), np.float32)
        if gate_queries is not None:
            gate_obs = gate_queries(int(index))
            gate_predicted = np.asarray(
                predict(state.predictor_params, fns.start_obs, jnp.asarray(xi), jnp.asarray(gate_obs, jnp.float32))
            )
        record = PolicyRecord(
            checkpoint=f"{label} update {int(index)} (held out)",
            sha256="",
            assessment_returns=np.asarray(xi, np.float64),
            fingerprint=None,
            start_obs=np.asarray(fns.start_obs),
            query_obs=query_obs[mine],
            gate_query_obs=gate_obs,
            deployment_returns=returns,
        )
        entries.append(calibration_entry(record, predicted, gate_predicted))
    return entries


def _gate_queries(ctx: SuiteContext, seed: int) -> Callable[[int], np.ndarray]:
    """The suite's query states s_D ~ mu_D, a fresh draw for each held-out policy index."""
    from evagate.envs.rollout import query_states_fn

    draw = query_states_fn(ctx.deployment, ctx.loaded.suite.deployment.query_states)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), 0x9A7E)  # a stream training's own keys never use
    return lambda index: np.asarray(draw(ctx.deployment.default_params(), jax.random.fold_in(base, index)))


def write_seed_bundle(
    fns: TrainFns, ctx: SuiteContext, state: RunnerState, seed: int, path: Path, training: dict[str, Any]
) -> Path:
    """One seed's bundle: the predictor-policy pair with its held-out calibration, or the policy
    alone where the run kept no predictor data (`TrainConfig.keeps_predictor_data`): a predictor
    that was never fitted, and no calibration to judge it by, is not shipped."""
    loaded = ctx.loaded
    policy_params = jax.device_get(state.policy_params)
    common = dict(
        env={"deployment": ctx.deployment.env_id, "assessment": ctx.assessment.env_id},
        observation_shape=ctx.deployment.observation_shape,
        action_space=ctx.deployment.action_space,
        policy=fns.policy,
        policy_params=policy_params,
        suite=SuiteRef(name=loaded.suite.name, sha256=loaded.sha256, protocol_sha256=loaded.protocol_sha256),
        training={**training, "seed": seed, "updates": int(state.update)},
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    if not fns.config.keeps_predictor_data:
        metadata = make_metadata(bundle_kind="policy", **common)
        return save_bundle(path, metadata, policy_params=policy_params, overwrite=True)
    predictor_params = jax.device_get(state.predictor_params)
    metadata = make_metadata(
        bundle_kind="pair",
        predictor=fns.predictor,
        predictor_params=predictor_params,
        calibration={
            "method": "held-out",
            "note": "every n-th policy of the run was held out from the predictor's fit; these are the newest",
            "provenance": "in-run",
            "policies": [
                entry.to_json() for entry in calibration_entries(fns, state, f"seed {seed}", _gate_queries(ctx, seed))
            ],
        },
        **common,
    )
    return save_bundle(path, metadata, policy_params=policy_params, predictor_params=predictor_params, overwrite=True)


def write_learning_curves(rows: list[dict[str, Any]], path: Path) -> None:
    """Episodic return and predictor MAE against environment steps, one line per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for cell in sorted({(row.get("beta", -1.0), row["seed"]) for row in rows}):
        mine = [row for row in rows if (row.get("beta", -1.0), row["seed"]) == cell]
        label = f"seed {cell[1]}" if cell[0] < 0 else f"beta {cell[0]:g}, seed {cell[1]}"
        steps = [row["env_steps"] for row in mine]
        axes[0].plot(steps, [row["episodic_return"] for row in mine], label=label)
        axes[1].plot(steps, [row["predictor_mae"] for row in mine], label=label)
    axes[0].set(xlabel="environment steps", ylabel="episodic return")
    axes[1].set(xlabel="environment steps", ylabel="predictor MAE (before its update)")
    axes[0].legend()
    fig.tight_layout()
    tmp = hidden_sibling(path, "tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
