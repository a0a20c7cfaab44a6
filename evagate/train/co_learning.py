"""The predictor's side of co-learning (appendix C): the batch's finished episodes become Monte
Carlo pairs (s_D, g(h_D)) with the Xi_A of the policy each is paired with; every n-th policy's go to
the held-out calibration ring, the rest to the fit's buffer; the predictor takes N_pred steps
(Eq. 44) on the m newest policies' data. Each function is unbatched (the caller vmaps over seeds)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from evagate.train.config import TrainConfig
from evagate.train.losses import predictor_loss
from evagate.train.parts import TrainParts
from evagate.train.state import Buffer, Episodes, RunnerState, Transition, fit_pool


class FinishedEpisodes(NamedTuple):
    """The batch's whole episodes that ended, at most Q of them (`episodes_per_policy`)."""

    start_obs: jax.Array  # [Q, *obs] s_D
    returns: jax.Array  # [Q] g(h_D)
    valid: jax.Array  # [Q] bool
    pair_xi: jax.Array  # [Q, k] Xi_A of the policy each is paired with
    pair_policy: jax.Array  # [Q] that policy's update
    ended: jax.Array  # [] episodes that ended (may exceed Q)
    mean_return: jax.Array  # [] their mean undiscounted return (the reported episodic return)


def finished_episodes(batch: Transition, episodes_at_start: Episodes, q: int) -> FinishedEpisodes:
    """Monte Carlo pairs (s_D, g(h_D)) for the predictor, and the reported return, from `batch`
    `[T, N, ...]` and the episodes in progress when it began (`[N, ...]`)."""
    n = batch.done.shape[1]
    obs_shape, k = batch.obs.shape[2:], batch.pair_xi.shape[-1]
    assert episodes_at_start.start_obs.shape == (n, *obs_shape), episodes_at_start.start_obs.shape
    done_flat = (batch.done & batch.counted).reshape(-1)
    finished = jnp.nonzero(done_flat, size=q, fill_value=0)[0]
    count = done_flat.sum()
    mean_return = jnp.sum(batch.finished_undiscounted * done_flat.reshape(batch.done.shape)) / jnp.maximum(count, 1)
    # s_D of an episode that started inside the batch is the observation at its first step; of one
    # already running, the start the batch began with. Gathered for the Q kept episodes only, so the
    # batch need not carry every step's s_D.
    env_index = finished % n
    started = batch.start_step.reshape(-1)[finished]
    in_batch_start = batch.obs[jnp.maximum(started, 0), env_index]
    start_obs = jnp.where(
        (started >= 0).reshape((-1,) + (1,) * len(obs_shape)), in_batch_start, episodes_at_start.start_obs[env_index]
    )
    return FinishedEpisodes(
        start_obs=start_obs,
        returns=batch.finished_return.reshape(-1)[finished],
        valid=jnp.arange(q) < count,
        pair_xi=batch.pair_xi.reshape((-1, k))[finished],
        pair_policy=batch.pair_policy.reshape(-1)[finished],
        ended=count,
        mean_return=mean_return,
    )


def store_finished(
    config: TrainConfig, buffer: Buffer, calibration: Buffer, finished: FinishedEpisodes, update_index: jax.Array
) -> tuple[Buffer, Buffer]:
    """Every n-th policy's data is held out from the fit: it calibrates the final predictor. A ring
    advances in an update that holds its kind of entry, and the fit's also in any update that is not
    held out (so with "end" pairing, the m slots are the m newest fitted policies)."""
    is_held = lambda policy: (policy % config.calibration_every) == config.calibration_every - 1
    held_entry = is_held(finished.pair_policy)
    fit_valid, held_valid = finished.valid & ~held_entry, finished.valid & held_entry
    entries = lambda valid: (finished.start_obs, finished.returns, valid, finished.pair_xi, finished.pair_policy)
    buffer = jax.lax.cond(
        fit_valid.any() | ~is_held(update_index), lambda b: b.add(*entries(fit_valid)), lambda b: b, buffer
    )
    calibration = jax.lax.cond(held_valid.any(), lambda c: c.add(*entries(held_valid)), lambda c: c, calibration)
    return buffer, calibration


def fit_predictor(
    parts: TrainParts, predictor_params: Any, predictor_opt: Any, fit_data: tuple, key: jax.Array, do_fit: jax.Array
) -> tuple[tuple[Any, Any], jax.Array]:
    """N_pred predictor updates (Eq. 44) on batches drawn from `fit_data` (`state.fit_pool`), or none
    when `do_fit` is False -> (params, opt state), losses `[N_pred]`."""
    config, predictor, start_obs = parts.config, parts.predictor, parts.start_obs

    def predictor_step(carry, step_key):
        p_params, p_opt = carry
        pool_query, pool_returns, pool_valid, pool_xi = fit_data
        weights = pool_valid / jnp.maximum(pool_valid.sum(), 1)
        index = jax.random.choice(step_key, weights.shape[0], (config.predictor_batch,), p=weights)
        query, target, xi = pool_query[index], pool_returns[index], pool_xi[index]
        loss, grads = jax.value_and_grad(
            lambda pp: predictor_loss(
                predictor.batch_values(pp, start_obs, xi, query),  # the stored states, embedded once
                target,
            )
        )(p_params)
        updates, p_opt = parts.predictor_tx.update(grads, p_opt, p_params)
        return (optax.apply_updates(p_params, updates), p_opt), loss

    def fit(carry):
        return jax.lax.scan(predictor_step, carry, jax.random.split(key, config.predictor_updates))

    def skip(carry):
        return carry, jnp.zeros(config.predictor_updates)

    return jax.lax.cond(do_fit, fit, skip, (predictor_params, predictor_opt))


def psi_and_grad(
    parts: TrainParts, predictor_params: Any, assess_returns: jax.Array, query_obs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """V_hat and dV_hat/dg(h_A) for each query `[S, *obs]` -> `[S]`, `[S, k]`."""
    value_and_grad = jax.value_and_grad(lambda g, q: parts.predictor.value(predictor_params, parts.start_obs, g, q))
    return jax.vmap(value_and_grad, in_axes=(None, 0))(assess_returns, query_obs)


def predictor_error(parts: TrainParts, predictor_params: Any, finished: FinishedEpisodes) -> jax.Array:
    """Mean |g(h_D) - psi(s_D; Xi_A)| `[]` over the finished episodes, before this update's fit."""
    predicted = parts.predictor.batch_values(predictor_params, parts.start_obs, finished.pair_xi, finished.start_obs)
    return jnp.sum(jnp.abs(finished.returns - predicted) * finished.valid) / jnp.maximum(finished.valid.sum(), 1)


def track_finished(
    parts: TrainParts, state: RunnerState, finished: FinishedEpisodes
) -> tuple[jax.Array, Buffer, Buffer]:
    """The predictor's error on the finished episodes (before this update's fit) and the buffers
    with them stored -> (MAE `[]`, buffer, calibration ring). Without `keeps_predictor_data` (plain A2C)
    nothing is stored and the MAE is NaN."""
    if not parts.config.keeps_predictor_data:
        return jnp.float32(jnp.nan), state.buffer, state.calibration
    mae = predictor_error(parts, state.predictor_params, finished)
    buffer, calibration = store_finished(parts.config, state.buffer, state.calibration, finished, state.update)
    return mae, buffer, calibration


def predictor_update(
    parts: TrainParts, state: RunnerState, buffer: Buffer, ready: jax.Array, key: jax.Array
) -> tuple[Any, Any, jax.Array, jax.Array]:
    """This update's predictor fit (Eq. 44) on the m newest policies' data (and the copies') ->
    (params, opt state, losses `[N_pred]`, whether it fitted). Under vmapped seeds `lax.cond`
    computes both branches, so a skipped fit saves time for one seed only. A frozen predictor's fit
    is left out of the program, which compiles faster."""
    config = parts.config
    if not config.fits_predictor:
        return state.predictor_params, state.predictor_opt, jnp.zeros(config.predictor_updates), jnp.bool_(False)
    do_fit = ready & (state.update % config.predictor_every == 0)
    (params, opt), losses = fit_predictor(
        parts, state.predictor_params, state.predictor_opt, fit_pool(buffer, state.population), key, do_fit
    )
    return params, opt, losses, do_fit
