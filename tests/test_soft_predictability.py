"""The soft EvA-RL objective on tabular MDPs (appendix A; the machinery of Figs. 6 and 7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.paper.soft_predictability import (
    discounted_values,
    policy_quality,
    predictability_quadratic,
    predictor_matrix,
    relaxed_upper_bound,
    soft_predictability_policy,
)
from evagate.paper.tabular_mdp import finite_horizon_q, random_mdp


def test_predictor_matrix_is_eq_9_by_hand():
    """phi = e1, e2, (1, 1) with assessment states 0 and 1: state 2 has f = (1, 1), so it predicts
    the mean of the two assessment values; states 0 and 1 predict their own."""
    phi = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    m = predictor_matrix(phi, (0, 1))
    np.testing.assert_allclose(m, [[1, 0, 0], [0, 1, 0], [0.5, 0.5, 0]])
    values = jnp.asarray([2.0, 4.0, 10.0])
    np.testing.assert_allclose(m @ values, [2.0, 4.0, 3.0])
    mu = jnp.asarray([0.25, 0.25, 0.5])
    # zeta^2 = sum_s mu(s) (V - V_hat)^2 = 0.5 * (10 - 3)^2
    np.testing.assert_allclose(values @ predictability_quadratic(m, mu) @ values, 24.5, rtol=1e-6)


@pytest.mark.slow
def test_discounted_values_match_the_finite_horizon_recursion():
    mdp = random_mdp(jax.random.PRNGKey(0), 5, 2, termination=0.2, gamma=0.9, horizon=200)
    policy = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(1), (5, 2)))
    q0 = finite_horizon_q(mdp, policy)[0]
    np.testing.assert_allclose(
        discounted_values(mdp.transitions, mdp.rewards, policy, 0.9), jnp.sum(policy * q0, axis=1), atol=1e-5
    )


def trials(count=24, betas=(0.0, 10.0, 100.0)):
    mu = jnp.full(5, 0.2)
    phi = jnp.asarray([[1.0, 0.1], [0.7, 0.4], [0.1, 1.0], [0.5, 0.6], [0.3, 0.9]])
    m = predictor_matrix(phi, (0, 2))

    def trial(key):
        p_key, r_key = jax.random.split(key)
        transitions = jax.random.dirichlet(p_key, jnp.ones(5), (5, 2))
        rewards = jax.random.uniform(r_key, (5, 2), minval=-1.0, maxval=1.0)

        def for_beta(beta):
            logits = soft_predictability_policy(transitions, rewards, mu, 0.9, m, beta, steps=1000)
            quality = policy_quality(transitions, rewards, mu, 0.9, m, jax.nn.softmax(logits))
            return quality.j, quality.j_hat, quality.zeta_squared

        return jax.vmap(for_beta)(jnp.asarray(betas))

    j, j_hat, zeta2 = jax.jit(jax.vmap(trial))(jax.random.split(jax.random.PRNGKey(2), count))
    return np.asarray(j), np.asarray(j_hat), np.asarray(zeta2), m, mu


def test_policy_quality_is_its_definition_computed_by_hand():
    """J = sum_s mu(s) V(s), J_hat = sum_s mu(s) V_hat(s) and zeta^2 = sum_s mu(s) (V - V_hat)^2,
    with V by value iteration (not the linear solve) and V_hat(s) the similarity-weighted mean of
    the assessment states' values, in plain loops."""
    rng = np.random.default_rng(3)
    transitions = rng.dirichlet(np.ones(5), (5, 2)) * 0.95  # 5% termination per step
    rewards, policy = rng.uniform(-1, 1, (5, 2)), rng.dirichlet(np.ones(2), 5)
    mu = rng.dirichlet(np.ones(5))
    phi = np.asarray([[1.0, 0.1], [0.7, 0.4], [0.1, 1.0], [0.5, 0.6], [0.3, 0.9]])
    assessment = (0, 2)
    values = np.zeros(5)
    for _ in range(2000):
        values = np.array(
            [sum(policy[s, a] * (rewards[s, a] + 0.9 * transitions[s, a] @ values) for a in range(2)) for s in range(5)]
        )
    predicted = np.zeros(5)
    for s in range(5):
        similarity = [phi[s] @ phi[i] for i in assessment]
        predicted[s] = sum(f * values[i] for f, i in zip(similarity, assessment, strict=True)) / sum(similarity)
    quality = policy_quality(
        jnp.asarray(transitions, jnp.float32),
        jnp.asarray(rewards, jnp.float32),
        jnp.asarray(mu, jnp.float32),
        0.9,
        predictor_matrix(jnp.asarray(phi, jnp.float32), assessment),
        jnp.asarray(policy, jnp.float32),
    )
    np.testing.assert_allclose(float(quality.j), mu @ values, rtol=1e-4)
    np.testing.assert_allclose(float(quality.j_hat), mu @ predicted, rtol=1e-4)
    np.testing.assert_allclose(float(quality.zeta_squared), mu @ (values - predicted) ** 2, rtol=1e-4)


@pytest.mark.slow
def test_lemma_3_2_on_every_trial_and_the_trade_off_of_proposition_3_1():
    j, j_hat, zeta2, _, _ = trials()
    # Lemma 3.2, trial by trial. It is Jensen's inequality, true of any V and M, so it checks the
    # arithmetic only; the quantities themselves are checked by hand in the test above.
    assert np.all((j - j_hat) ** 2 <= zeta2 + 1e-7)
    mean_j, mean_zeta2 = j.mean(axis=0), zeta2.mean(axis=0)
    assert mean_zeta2[0] > mean_zeta2[1] > mean_zeta2[2], mean_zeta2  # predictability rises with beta
    assert mean_j[0] > mean_j[1] > mean_j[2], mean_j  # and the return falls (fixed predictor)
    assert mean_zeta2[2] < 0.5 * mean_zeta2[0]


@pytest.mark.slow
def test_beta_zero_finds_the_optimal_policy():
    """With beta = 0, gradient ascent from uniform logits reaches the value of policy iteration."""
    mdp = random_mdp(jax.random.PRNGKey(5), 5, 2, termination=0.0, gamma=0.9)
    mu = jnp.full(5, 0.2)
    m = predictor_matrix(jnp.ones((5, 1)), (0, 2))
    logits = soft_predictability_policy(mdp.transitions, mdp.rewards, mu, 0.9, m, jnp.float32(0.0), steps=3000)
    learned = mu @ discounted_values(mdp.transitions, mdp.rewards, jax.nn.softmax(logits), 0.9)
    policy = jnp.full((5, 2), 0.5)
    for _ in range(50):  # policy iteration
        v = discounted_values(mdp.transitions, mdp.rewards, policy, 0.9)
        policy = jax.nn.one_hot(jnp.argmax(mdp.rewards + 0.9 * mdp.transitions @ v, axis=1), 2)
    optimal = mu @ discounted_values(mdp.transitions, mdp.rewards, policy, 0.9)
    assert abs(float(learned - optimal)) < 1e-2 * max(1.0, abs(float(optimal)))


def test_the_a3_number_is_not_a_bound_when_values_are_constant():
    """All rewards 1: V = 10 everywhere, zeta = 0 (the predictor averages constants exactly), so
    epsilon sqrt(mu^T Q^+ mu) = 0 < J = 10: the number of appendix A.3 bounds nothing here."""
    mu = jnp.full(5, 0.2)
    phi = jnp.asarray([[1.0, 0.1], [0.7, 0.4], [0.1, 1.0], [0.5, 0.6], [0.3, 0.9]])
    m = predictor_matrix(phi, (0, 2))
    transitions = jax.random.dirichlet(jax.random.PRNGKey(0), jnp.ones(5), (5, 2))
    quality = policy_quality(transitions, jnp.ones((5, 2)), mu, 0.9, m, jnp.full((5, 2), 0.5))
    np.testing.assert_allclose(quality.j, 10.0, rtol=1e-5)
    assert float(quality.zeta_squared) < 1e-5  # zero but for float32 rounding
    bound = relaxed_upper_bound(predictability_quadratic(m, mu), mu, jnp.sqrt(quality.zeta_squared))
    assert float(bound) < 1.0 < float(quality.j)
