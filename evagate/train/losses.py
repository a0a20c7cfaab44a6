"""Small pure losses on one unbatched trajectory or sample (rlax's habit); callers vmap them.

- `gae_advantages`: generalised advantage estimation, PureJaxRL's backward scan.
- `a2c_loss`: policy gradient + value regression - entropy bonus (PureJaxRL's coefficients).
- `predictor_loss`: Eq. 44, regression of deployment Monte Carlo returns.
- `deployment_penalty_score` + `predictability_penalty`: a surrogate whose gradient is Eq. 7's
  penalty term, 2 beta (g(h_D) - psi(s_D; Xi_A)) (grad g(h_D) - sum_i dpsi/dg(h_A^i) grad g(h_A^i)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

sg = jax.lax.stop_gradient


def gae_advantages(
    rewards: jax.Array, values: jax.Array, dones: jax.Array, last_value: jax.Array, gamma: float, lam: float
) -> tuple[jax.Array, jax.Array]:
    """rewards, values, dones `[T]`, last_value `[]` -> (advantages `[T]`, value targets `[T]`).

    `dones[t]` marks that the episode ended at step t, so nothing bootstraps across it."""
    assert rewards.shape == values.shape == dones.shape and rewards.ndim == 1, (rewards.shape, values.shape)
    next_values = jnp.concatenate([values[1:], last_value[None]])

    def backward(gae, inputs):
        reward, value, next_value, done = inputs
        not_done = 1.0 - done.astype(jnp.float32)
        delta = reward + gamma * next_value * not_done - value
        gae = delta + gamma * lam * not_done * gae
        return gae, gae

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(last_value), (rewards, values, next_values, dones), reverse=True
    )
    return advantages, advantages + values


def a2c_loss(
    log_probs: jax.Array,
    entropies: jax.Array,
    values: jax.Array,
    advantages: jax.Array,
    targets: jax.Array,
    vf_coef: float = 0.5,
    ent_coef: float = 0.01,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """log pi(a_t|s_t), policy entropies, values, advantages, targets, all `[T]` -> (loss `[]`, parts).

    Any action distribution: the policy kind computes the log-probabilities and entropies."""
    assert (
        log_probs.ndim == 1 and log_probs.shape == entropies.shape == values.shape == advantages.shape == targets.shape
    )
    policy_loss = -jnp.mean(log_probs * sg(advantages))
    value_loss = 0.5 * jnp.mean((values - sg(targets)) ** 2)
    entropy = jnp.mean(entropies)
    loss = policy_loss + vf_coef * value_loss - ent_coef * entropy
    return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy}


def predictor_loss(predicted: jax.Array, deployment_returns: jax.Array) -> jax.Array:
    """Eq. 44: predicted psi(s_D; Xi_A) `[B]`, Monte Carlo targets g(h_D) `[B]` -> mean squared error `[]`."""
    assert predicted.shape == deployment_returns.shape and predicted.ndim == 1
    return jnp.mean((deployment_returns - predicted) ** 2)


def reward_to_go(rewards: jax.Array, alive: jax.Array, gamma: float) -> jax.Array:
    """G_t = sum_{t' >= t} gamma^(t'-t) r_t' of one masked trajectory: rewards, alive `[T]` -> `[T]`."""
    assert rewards.shape == alive.shape and rewards.ndim == 1

    def backward(carry, inputs):
        reward, live = inputs
        carry = live * (reward + gamma * carry)
        return carry, carry

    return jax.lax.scan(backward, jnp.zeros((), rewards.dtype), (rewards, alive), reverse=True)[1]


def score_surrogate(log_probs: jax.Array, rewards: jax.Array, alive: jax.Array, gamma: float) -> jax.Array:
    """REINFORCE surrogate of one trajectory: its gradient estimates grad g(h).

    log_probs (of the actions taken, differentiable), rewards, alive `[T]` -> `[]`. Discounting of
    the score terms follows the trajectory's gamma (gamma_A = 1 for assessment rollouts)."""
    assert log_probs.shape == rewards.shape == alive.shape and log_probs.ndim == 1
    discounts = gamma ** jnp.arange(log_probs.shape[0], dtype=jnp.float32)
    return jnp.sum(alive * discounts * log_probs * sg(reward_to_go(rewards, alive, gamma)))


def deployment_penalty_score(
    log_probs: jax.Array, advantages: jax.Array, errors: jax.Array, discounts: jax.Array, weights: jax.Array
) -> jax.Array:
    """The deployment half of Eq. 7's penalty gradient, over one batch of timesteps.

    log_probs (differentiable), advantages, errors e(s_D) = V(s_D) - psi(s_D; Xi_A) of each step's
    episode start s_D, discounts gamma^(t - t_start), weights (0 for steps of episodes whose start
    was not drawn, the inverse drawing rate for the others, so the mean stays unbiased) `[T]` -> `[]`.
    Its gradient, mean_t e gamma^age grad log pi A_t, estimates c E_{s_D}[e(s_D) grad V(s_D)], where
    c is the number of episode starts per batch step (each episode's discounted score sum is counted
    once per start, in expectation)."""
    assert log_probs.shape == advantages.shape == errors.shape == discounts.shape == weights.shape
    return jnp.mean(sg(weights) * sg(errors) * discounts * log_probs * sg(advantages))


def predictability_penalty(
    deployment_score: jax.Array, assessment_scores: jax.Array, assessment_weights: jax.Array, beta: float
) -> jax.Array:
    """A surrogate loss whose gradient is Eq. 7's penalty gradient,
    2 beta E_{s_D}[e(s_D) (grad V(s_D) - sum_i dpsi/dg(h_A^i) grad g(h_A^i))].

    deployment_score: `deployment_penalty_score` `[]`; assessment_scores: `score_surrogate` of each
    assessment start-state's rollouts `[k]`; assessment_weights: c E_{s_D}[e(s_D) dpsi(s_D)/dg(h_A^i)]
    `[k]` (jax.grad of the predictor with respect to its return inputs). Errors and weights are
    constants (stop_gradient); the caller draws them from rollouts independent of the scores', so
    their product is not biased by a correlation. -> `[]`, added to the loss that is minimised."""
    assert deployment_score.shape == () and assessment_scores.shape == assessment_weights.shape
    return 2.0 * beta * (deployment_score - jnp.sum(sg(assessment_weights) * assessment_scores))
