"""train/losses.py on hand-worked numbers, under jit and without."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.train.losses import (
    a2c_loss,
    deployment_penalty_score,
    gae_advantages,
    predictability_penalty,
    predictor_loss,
    reward_to_go,
    score_surrogate,
)

both = pytest.mark.parametrize("wrap", [lambda f: f, jax.jit], ids=["eager", "jit"])


@both
def test_gae_with_lambda_one_is_the_discounted_return_minus_the_value(wrap):
    rewards = jnp.array([1.0, 0.0, 2.0])
    values = jnp.array([0.5, 0.5, 0.5])
    dones = jnp.array([False, False, False])
    adv, targets = wrap(lambda *a: gae_advantages(*a, 0.5, 1.0))(rewards, values, dones, jnp.float32(4.0))
    # G_0 = 1 + 0.5*0 + 0.25*2 + 0.125*4 = 2.0; G_1 = 0 + 0.5*2 + 0.25*4 = 2.0; G_2 = 2 + 0.5*4 = 4.0
    np.testing.assert_allclose(targets, [2.0, 2.0, 4.0], rtol=1e-6)
    np.testing.assert_allclose(adv, [1.5, 1.5, 3.5], rtol=1e-6)


@both
def test_gae_does_not_bootstrap_across_a_done(wrap):
    rewards, values = jnp.array([1.0, 1.0]), jnp.array([0.0, 0.0])
    adv, _ = wrap(lambda *a: gae_advantages(*a, 0.9, 0.95))(
        rewards, values, jnp.array([True, False]), jnp.float32(10.0)
    )
    # step 0 ends its episode: advantage = r_0; step 1: 1 + 0.9 * 10
    np.testing.assert_allclose(adv, [1.0, 10.0], rtol=1e-6)


@both
def test_a2c_loss_parts(wrap):
    # pi = (0.25, 0.75) took action 1, pi = (0.5, 0.5) took action 0
    log_probs = jnp.log(jnp.array([0.75, 0.5]))
    entropies = jnp.array([-(0.25 * np.log(0.25) + 0.75 * np.log(0.75)), np.log(2)])
    values, targets = jnp.array([1.0, 2.0]), jnp.array([2.0, 2.0])
    advantages = jnp.array([1.0, -2.0])
    loss, parts = wrap(a2c_loss)(log_probs, entropies, values, advantages, targets)
    policy = -(np.log(0.75) * 1.0 + np.log(0.5) * -2.0) / 2
    value = 0.5 * (1.0 + 0.0) / 2
    entropy = (-(0.25 * np.log(0.25) + 0.75 * np.log(0.75)) + np.log(2)) / 2
    np.testing.assert_allclose(parts["policy_loss"], policy, rtol=1e-5)
    np.testing.assert_allclose(parts["value_loss"], value, rtol=1e-5)
    np.testing.assert_allclose(parts["entropy"], entropy, rtol=1e-5)
    np.testing.assert_allclose(loss, policy + 0.5 * value - 0.01 * entropy, rtol=1e-5)


def test_predictor_loss_is_eq_44():
    np.testing.assert_allclose(predictor_loss(jnp.array([1.0, 2.0]), jnp.array([2.0, 4.0])), (1 + 4) / 2)


@both
def test_reward_to_go_stops_at_the_first_done(wrap):
    rtg = wrap(lambda r, a: reward_to_go(r, a, 0.5))(jnp.array([1.0, 2.0, 4.0]), jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(rtg, [2.0, 2.0, 0.0])


def test_score_surrogate_gradient_is_reinforce():
    """d/dlogp_t of the surrogate = gamma^t G_t: with gamma = 1, rewards (1, 2): (3, 2)."""
    grad = jax.grad(lambda lp: score_surrogate(lp, jnp.array([1.0, 2.0]), jnp.ones(2), 1.0))(jnp.zeros(2))
    np.testing.assert_allclose(grad, [3.0, 2.0])


def test_penalty_gradient_is_two_beta_error_times_the_gradient_difference():
    """grad = 2 beta (grad dep - sum_i w_i grad g_A^i); beta = 0.1, w = (0.5, 0.25)."""

    def penalty(scores):
        return predictability_penalty(scores[0], scores[1:], jnp.array([0.5, 0.25]), 0.1)

    grad = jax.grad(penalty)(jnp.zeros(3))
    np.testing.assert_allclose(grad, [0.2, -0.1, -0.05], rtol=1e-6)
    # The weights are constants: the surrogate gives them no gradient of their own.
    grad_w = jax.grad(lambda w: predictability_penalty(jnp.float32(1.0), jnp.ones(2), w, 0.1))(jnp.ones(2))
    np.testing.assert_array_equal(grad_w, [0.0, 0.0])


def test_deployment_penalty_score_weights_each_step_by_its_episode_error():
    """d/dlogp_t = e_t gamma^age_t A_t w_t / T: e = (2, 2, -1), discounts (1, .5, 1), A = (1, 1, 3), weights (1, 1, 0)."""
    grad = jax.grad(
        lambda lp: deployment_penalty_score(
            lp,
            jnp.array([1.0, 1.0, 3.0]),
            jnp.array([2.0, 2.0, -1.0]),
            jnp.array([1.0, 0.5, 1.0]),
            jnp.array([1.0, 1.0, 0.0]),
        )
    )(jnp.zeros(3))
    np.testing.assert_allclose(grad, [2 / 3, 1 / 3, 0.0], rtol=1e-6)
