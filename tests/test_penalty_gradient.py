"""The predictability penalty's gradient estimator against the exact gradient of Eq. 13.

A tabular MDP small enough that everything is a linear solve: 6 states, 2 actions, stochastic
transitions with a termination probability, a softmax policy over a table of logits, and the
linear predictor of Eq. 3 over k = 2 assessment start-states (the first two states). With the
assessment environment equal to deployment (the analysis's setting) and the predictor linear in the
returns, E[psi(s; Xi_A)] = V_hat(s) = diag(F 1)^-1 F V(s), so

    grad_theta  sum_s mu_D(s) (V(s) - V_hat(s))^2          (Eq. 13's penalty term)

is what the estimator must average to. The estimator is the one training composes from
`evagate.train.losses` (see `train.penalty_inputs`): errors e(s_D) = V(s_D) - psi(s_D; Xi_A) with
Xi_A from one set of assessment rollouts, deployment scores gamma^t grad log pi A_t on independent
deployment episodes, and chain-rule scores on a second, independent set of assessment rollouts.
Drawing e and the scores from independent rollouts is what keeps E[e * score] = E[e] E[score]
(one set for both adds -Cov(psi(Xi_A), score), of order Var(g(h_A)) / M).

What remains biased in training and is not modelled here: there e uses the critic's V(s_D) (exact
here), and the transformer is not linear in its return inputs, so E[psi(Xi_A)] != psi(E[Xi_A])
when M is small (Jensen's gap).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.train.losses import deployment_penalty_score, predictability_penalty, reward_to_go, score_surrogate

N_STATES, N_ACTIONS, K = 6, 2, 2
GAMMA = 0.9
HORIZON = 48  # survival 0.8^48 ~ 2e-5: episodes end well inside it
TERMINATION = 0.2
EPISODES, BATCHES = 256, 500
M = 8  # assessment rollouts per start state in each set (the suite's rollouts_per_state)


def make_mdp(key):
    p_key, r_key, phi_key, mu_key, theta_key = jax.random.split(key, 5)
    transitions = jax.random.dirichlet(p_key, jnp.ones(N_STATES), (N_STATES, N_ACTIONS)) * (1 - TERMINATION)
    rewards = jax.random.uniform(r_key, (N_STATES, N_ACTIONS), minval=-1.0, maxval=1.0)
    phi = jax.random.uniform(phi_key, (N_STATES, 3), minval=0.1, maxval=1.0)  # positive inner products
    mu = jax.random.dirichlet(mu_key, jnp.ones(N_STATES) * 2.0)
    theta = jax.random.normal(theta_key, (N_STATES, N_ACTIONS))
    return transitions, rewards, phi, mu, theta


def exact_values(theta, transitions, rewards):
    """V^pi `[n]` by a linear solve (termination is the mass missing from `transitions`)."""
    pi = jax.nn.softmax(theta)
    p_pi = jnp.einsum("sa,sat->st", pi, transitions)
    r_pi = jnp.sum(pi * rewards, axis=1)
    return jnp.linalg.solve(jnp.eye(N_STATES) - GAMMA * p_pi, r_pi)


def similarity(phi):
    """f(s, s^i) = phi(s)^T phi(s^i) for the k assessment start-states `[n, k]`."""
    return phi @ phi[:K].T


def linear_predictor(f_row, assess_returns):
    """Eq. 3 for one query: f(s, s^i) `[k]`, g(h^i) `[k]` -> []."""
    return jnp.sum(f_row * assess_returns) / jnp.sum(f_row)


def exact_penalty(theta, transitions, rewards, phi, mu):
    """Eq. 13's penalty, V^T (I - D^-1 F)^T diag(mu) (I - D^-1 F) V, written per state."""
    values = exact_values(theta, transitions, rewards)
    f = similarity(phi)
    v_hat = jax.vmap(linear_predictor, in_axes=(0, None))(f, values[:K])
    return jnp.sum(mu * (values - v_hat) ** 2)


def rollouts(key, starts, theta, transitions, rewards):
    """Episodes from `starts` `[B]`: states, actions, rewards, alive `[B, HORIZON]`."""

    def one(start, key):
        def step(carry, step_key):
            state, alive = carry
            act_key, next_key = jax.random.split(step_key)
            action = jax.random.categorical(act_key, theta[state])
            p_next = transitions[state, action]
            next_state = jax.random.categorical(next_key, jnp.log(jnp.append(p_next, 1.0 - p_next.sum())))
            out = (state, action, rewards[state, action], alive)
            done = next_state == N_STATES
            return (jnp.minimum(next_state, N_STATES - 1), alive * (1.0 - done)), out

        return jax.lax.scan(step, (start, jnp.float32(1.0)), jax.random.split(key, HORIZON))[1]

    return jax.vmap(one)(starts, jax.random.split(key, starts.shape[0]))


def estimate(key, theta, transitions, rewards, phi, mu):
    """One batch's estimate of grad Eq. 13's penalty (up to the rate c = 1 / HORIZON, which
    `deployment_penalty_score`'s per-step mean and the weights share)."""
    start_key, deploy_key, set1_key, set2_key = jax.random.split(key, 4)
    values = jax.lax.stop_gradient(exact_values(theta, transitions, rewards))  # the critic, exact here
    f = similarity(phi)
    assess_starts = jnp.repeat(jnp.arange(K), M)  # [k * M]

    # Xi_A (set 1): one assessment return per start state, which the predictor reads.
    _, _, set1_rewards, set1_alive = rollouts(set1_key, assess_starts, theta, transitions, rewards)
    xi = jnp.sum(set1_rewards * set1_alive * GAMMA ** jnp.arange(HORIZON), axis=1).reshape(K, M).mean(1)  # [k]

    # Deployment episodes from mu_D and their errors e(s_D) = V(s_D) - psi(s_D; Xi_A).
    starts = jax.random.choice(start_key, N_STATES, (EPISODES,), p=mu)
    states, actions, deploy_rewards, alive = rollouts(deploy_key, starts, theta, transitions, rewards)
    psi, dpsi_dg = jax.vmap(jax.value_and_grad(linear_predictor, argnums=1), in_axes=(0, None))(f[starts], xi)
    errors = values[starts] - psi  # [B]
    advantages = jax.vmap(lambda r, a: reward_to_go(r, a, GAMMA))(deploy_rewards, alive) - values[states]
    discounts = jnp.broadcast_to(GAMMA ** jnp.arange(HORIZON), states.shape)
    rate = 1.0 / HORIZON  # one episode start per HORIZON steps of the flattened batch
    weights = rate * jnp.mean(errors[:, None] * dpsi_dg, axis=0)  # [k]

    # Set 2, independent of set 1: the chain-rule scores.
    score_states, score_actions, score_rewards, score_alive = rollouts(set2_key, assess_starts, theta, transitions,
                                                                       rewards)

    def surrogate(theta):
        log_pi = jax.nn.log_softmax(theta)
        deploy = deployment_penalty_score(
            log_pi[states, actions].reshape(-1), advantages.reshape(-1),
            jnp.repeat(errors, HORIZON), discounts.reshape(-1), alive.reshape(-1),
        )
        scores = jax.vmap(lambda lp, r, a: score_surrogate(lp, r, a, GAMMA))(
            log_pi[score_states, score_actions], score_rewards, score_alive
        ).reshape(K, M).mean(1)  # [k]
        return predictability_penalty(deploy, scores, weights, beta=1.0)

    return jax.grad(surrogate)(theta) / rate  # undo the shared rate: an estimate of the gradient


@functools.cache
def batch_estimates():
    mdp = make_mdp(jax.random.PRNGKey(7))
    batched = jax.jit(jax.vmap(lambda k: estimate(k, *mdp[-1:], *mdp[:4])))
    estimates = batched(jax.random.split(jax.random.PRNGKey(0), BATCHES))
    exact = jax.grad(exact_penalty)(mdp[4], *mdp[:4])
    return np.asarray(estimates), np.asarray(exact)


def cosine(a, b):
    return float(np.sum(a * b) / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.mark.slow
def test_exact_gradient_of_eq_13_is_what_the_linear_solve_says():
    """The exact side, checked by central differences on the closed form."""
    transitions, rewards, phi, mu, theta = make_mdp(jax.random.PRNGKey(7))
    exact = jax.grad(exact_penalty)(theta, transitions, rewards, phi, mu)
    eps = 1e-3
    bump = jnp.zeros_like(theta).at[2, 1].set(eps)
    numeric = (exact_penalty(theta + bump, transitions, rewards, phi, mu)
               - exact_penalty(theta - bump, transitions, rewards, phi, mu)) / (2 * eps)
    np.testing.assert_allclose(exact[2, 1], numeric, rtol=2e-2, atol=1e-4)
    assert np.linalg.norm(exact) > 1e-2  # a gradient worth matching


@pytest.mark.slow
def test_mean_penalty_gradient_estimate_matches_eq_13():
    estimates, exact = batch_estimates()
    mean = estimates.mean(axis=0)
    assert cosine(mean, exact) >= 0.98, (mean, exact)  # measured: 0.998
    assert 0.9 < np.linalg.norm(mean) / np.linalg.norm(exact) < 1.1  # measured: 1.016
    # And not by luck of the noise: one batch alone is far off.
    assert cosine(estimates[0], exact) < 0.9
