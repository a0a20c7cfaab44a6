"""Training's predictability-penalty gradient estimator against the exact gradient of Eq. 13.

A tabular MDP small enough that everything is a linear solve: 6 states, 2 actions, stochastic
transitions with a termination probability, a softmax policy over a table of logits, and the
linear predictor of Eq. 3 over k = 2 assessment start-states (the first two states). With the
assessment environment equal to deployment (the analysis's setting) and the predictor linear in the
returns, E[psi(s; Xi_A)] = V_hat(s) = diag(F 1)^-1 F V(s), so

    grad_theta  sum_s mu_D(s) (V(s) - V_hat(s))^2          (Eq. 13's penalty term)

is what the estimator must average to. The estimator is the code that trains, run on the MDP as
a jittable environment: `train.rollouts.collect_batch` (N envs with automatic resets, so episodes
overlap the batches' edges), `batch_advantages` (GAE with the critic), `train.penalty.penalty_inputs` (a fixed number of
episode starts drawn per batch) and `train.eva_a2c.policy_objective`, with assessment rollouts for
Xi_A and, independently, for the chain-rule scores.

What remains biased in training and is not modelled here: there e uses a learnt critic's V(s_D)
(exact here), and the transformer is not linear in its return inputs, so E[psi(Xi_A)] != psi(E[Xi_A])
when M is small (Jensen's gap).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

from conftest import compiled_with_full_optimization
from evagate.envs.base import ActionSpace, EnvStep
from evagate.train.config import TrainConfig
from evagate.train.eva_a2c import batch_advantages, policy_objective
from evagate.train.parts import TrainParts
from evagate.train.penalty import penalty_inputs
from evagate.train.rollouts import StepCarry, assessment_returns, assessment_rollouts, collect_batch, env_step
from evagate.train.state import Episodes, RunnerState

N_STATES, N_ACTIONS, K = 6, 2, 2
GAMMA = 0.9
# Assessment steps: the return's tail past them is below gamma^100 / (1 - gamma) ~ 3e-4, a bias far
# under the noise of the 1024 runs' mean gradient (about 1% of its norm).
HORIZON = 100
# Termination probability per state: episodes from different starts differ in length, so an
# estimator that over-weights long episodes (those in progress at a batch edge) would show it.
TERMINATION = jnp.linspace(0.03, 0.6, 6)
M = 4  # assessment rollouts per start state in each set (the suite's rollouts_per_state)
NUM_ENVS, NUM_STEPS = 32, 2  # two-step batches: most candidate starts are episodes in progress at the edge
PENALTY_STARTS = 16  # of the ~ 32 + 32 / 8 candidate starts of a batch
BURN_IN_STEPS, MEASURED, RUNS = 200, 8, 1024


def make_mdp(key):
    p_key, r_key, phi_key, mu_key, theta_key = jax.random.split(key, 5)
    transitions = (
        jax.random.dirichlet(p_key, jnp.ones(N_STATES), (N_STATES, N_ACTIONS)) * (1 - TERMINATION)[:, None, None]
    )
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


def tabular_values(theta, transitions, rewards):
    """V^pi as a function of the logits, with its gradient stopped: the critic, exact here."""
    return jax.lax.stop_gradient(exact_values(theta, transitions, rewards))


class TabularEnv:
    """The MDP as a jittable environment adapter: one-hot observations, termination where the
    transition mass is missing, starts drawn from mu_D, no time limit."""

    action_space = ActionSpace("discrete", n=N_ACTIONS)
    observation_shape = (N_STATES,)

    def __init__(self, transitions, rewards, mu):
        self.transitions, self.rewards, self.mu = transitions, rewards, mu

    def default_params(self):
        return None

    def with_time_limit(self, params, horizon):
        return params

    def reset(self, key, params):
        state = jax.random.categorical(key, jnp.log(self.mu))
        return jax.nn.one_hot(state, N_STATES), state

    def reset_to(self, stored, params):
        return jax.nn.one_hot(stored, N_STATES), stored

    def step(self, key, state, action, params):
        p_next = self.transitions[state, action]
        next_state = jax.random.categorical(key, jnp.log(jnp.append(p_next, 1.0 - p_next.sum())))
        terminated = next_state == N_STATES
        next_state = jnp.minimum(next_state, N_STATES - 1)
        return EnvStep(
            jax.nn.one_hot(next_state, N_STATES), next_state, self.rewards[state, action], terminated, jnp.bool_(False)
        )


class TabularPolicy:
    """Softmax over a table of logits (the params), with the exact V^pi as its critic."""

    def __init__(self, transitions, rewards):
        self.transitions, self.rewards = transitions, rewards

    def evaluate(self, theta, obs, actions):
        log_pi = jax.nn.log_softmax(obs @ theta)
        log_prob = jnp.take_along_axis(log_pi, actions[..., None], -1)[..., 0]
        return log_prob, -jnp.sum(jnp.exp(log_pi) * log_pi, -1), self.value(theta, obs)

    def value(self, theta, obs):
        return obs @ tabular_values(theta, self.transitions, self.rewards)

    def action(self, theta, obs, key):
        return jax.random.categorical(key, obs @ theta)

    def sample(self, theta, obs, key):
        return jax.random.categorical(key, obs @ theta), self.value(theta, obs)


def training_parts(transitions, rewards, mu):
    """Training's static parts around the tabular MDP, with the penalty at beta = 1 and raw advantages."""
    config = TrainConfig(
        num_envs=NUM_ENVS,
        num_steps=NUM_STEPS,
        gamma=GAMMA,
        gae_lambda=0.95,
        deployment_horizon=10**6,
        assessment_horizon=HORIZON,
        assessment_gamma=GAMMA,
        rollouts_per_state=M,
        beta=1.0,
        penalty_starts=PENALTY_STARTS,
        normalize_advantages=False,
        vf_coef=0.0,
        ent_coef=0.0,
    )
    env = TabularEnv(transitions, rewards, mu)
    return TrainParts(
        config=config,
        policy=TabularPolicy(transitions, rewards),
        predictor=None,
        deployment=env,
        assessment=env,
        env_params=None,
        assess_params=None,
        start_states=jnp.arange(K),
        start_obs=jax.nn.one_hot(jnp.arange(K), N_STATES),
        policy_tx=None,
        predictor_tx=None,
        pair_until=0,
    )


def fresh_episodes(env, key):
    """NUM_ENVS environments reset from mu_D, each at the start of a counted episode."""
    obs, env_state = jax.vmap(lambda kk: env.reset(kk, None))(jax.random.split(key, NUM_ENVS))
    episodes = Episodes(
        obs,
        jnp.zeros(NUM_ENVS, jnp.int32),
        jnp.zeros(NUM_ENVS),
        jnp.zeros(NUM_ENVS),
        jnp.ones(NUM_ENVS, bool),
        jnp.zeros((NUM_ENVS, K)),
        jnp.full((NUM_ENVS,), -1, jnp.int32),
    )
    return obs, env_state, episodes


def training_estimates(key, parts, theta, phi):
    """Penalty-gradient estimates from `MEASURED` consecutive A2C batches of one run, after
    `BURN_IN_STEPS` steps: episodes overlap the batches' edges, as in training. The estimator is
    training's own: `collect_batch`, GAE, `penalty_inputs`, `policy_objective`. Each estimate is
    divided by the mean rate of episode starts per step, 1 / E[episode length], as the penalty's
    deployment score and weights both carry that rate."""
    config, env = parts.config, parts.deployment
    f = similarity(phi)
    reset_key, key = jax.random.split(key)
    obs, env_state, episodes = fresh_episodes(env, reset_key)
    # Burn-in: the envs run until episode ages are near their stationary distribution (the longest
    # mean episode is ~ 1 / 0.03 steps), as they are in training after its first updates.
    burn_in = StepCarry(
        params=theta,
        xi_returns=jnp.zeros(K),
        update_index=jnp.int32(0),
        env_state=env_state,
        obs=obs,
        episodes=episodes,
        start_step=jnp.full((NUM_ENVS,), -1, jnp.int32),
        step_index=jnp.int32(0),
    )
    burn_in, _ = jax.lax.scan(
        lambda c, kk: env_step(parts, c, kk), burn_in, jax.random.split(jax.random.fold_in(key, 1), BURN_IN_STEPS)
    )
    state = RunnerState(
        policy_params=theta,
        policy_opt=None,
        predictor_params=None,
        predictor_opt=None,
        env_state=burn_in.env_state,
        obs=burn_in.obs,
        episodes=burn_in.episodes,
        buffer=None,
        calibration=None,
        key=key,
        update=jnp.int32(0),
    )

    def psi_and_grad(xi, query_obs):
        return jax.vmap(jax.value_and_grad(linear_predictor, argnums=1), in_axes=(0, None))(query_obs @ f, xi)

    def one_batch(state, batch_key):
        assess_key, score_key, step_key, draw_key = jax.random.split(batch_key, 4)
        xi = assessment_returns(assessment_rollouts(parts, theta, assess_key), GAMMA)
        score_rollouts = assessment_rollouts(parts, theta, score_key)
        carry, batch = collect_batch(parts, state, xi, step_key)
        advantages, targets = batch_advantages(config, batch, parts.policy.value(theta, carry.obs))
        penalty = penalty_inputs(
            lambda o: parts.policy.value(theta, o),
            lambda o: psi_and_grad(xi, o),
            batch,
            state.episodes,
            draw_key,
            config.penalty_starts,
            GAMMA,
        )
        objective = lambda p, on: policy_objective(
            parts, p, batch, advantages, targets, penalty, score_rollouts, 1.0, jnp.bool_(on)
        )[0]
        # The objective's A2C policy term stays when the penalty is off: the difference is the penalty's.
        gradient = jax.grad(objective)(theta, True) - jax.grad(objective)(theta, False)
        next_state = state.replace(
            env_state=carry.env_state, obs=carry.obs, episodes=carry.episodes, update=state.update + 1
        )
        return next_state, gradient

    _, gradients = jax.lax.scan(one_batch, state, jax.random.split(jax.random.fold_in(key, 2), MEASURED))
    return gradients * mean_episode_length(theta, parts.deployment.transitions, parts.deployment.mu)


def mean_episode_length(theta, transitions, mu):
    """E[steps until termination] from mu_D under pi: mu^T (I - P_pi)^-1 1."""
    p_pi = jnp.einsum("sa,sat->st", jax.nn.softmax(theta), transitions)
    return mu @ jnp.linalg.solve(jnp.eye(N_STATES) - p_pi, jnp.ones(N_STATES))


@pytest.fixture(scope="module")
def batch_estimates():
    """Penalty-gradient estimates of RUNS training runs, MEASURED batches each, and the exact gradient."""
    transitions, rewards, phi, mu, theta = make_mdp(jax.random.PRNGKey(7))
    parts = training_parts(transitions, rewards, mu)
    keys = jax.random.split(jax.random.PRNGKey(0), RUNS)
    runs = compiled_with_full_optimization(jax.vmap(lambda k: training_estimates(k, parts, theta, phi)), keys)
    estimates = runs(keys).reshape(RUNS * MEASURED, N_STATES, N_ACTIONS)
    exact = jax.jit(jax.grad(exact_penalty))(theta, transitions, rewards, phi, mu)
    return np.asarray(estimates), np.asarray(exact)


def cosine(a, b):
    return float(np.sum(a * b) / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.mark.slow
def test_exact_gradient_of_eq_13_is_what_the_linear_solve_says():
    """The exact side, checked by central differences on the closed form."""
    transitions, rewards, phi, mu, theta = make_mdp(jax.random.PRNGKey(7))
    exact = jax.jit(jax.grad(exact_penalty))(theta, transitions, rewards, phi, mu)
    eps = 1e-3
    bump = jnp.zeros_like(theta).at[2, 1].set(eps)
    penalty = jax.jit(exact_penalty)
    numeric = (
        penalty(theta + bump, transitions, rewards, phi, mu) - penalty(theta - bump, transitions, rewards, phi, mu)
    ) / (2 * eps)
    np.testing.assert_allclose(exact[2, 1], numeric, rtol=2e-2, atol=1e-4)
    assert np.linalg.norm(exact) > 1e-2  # a gradient worth matching


@pytest.mark.slow
def test_mean_penalty_gradient_estimate_matches_eq_13(batch_estimates):
    estimates, exact = batch_estimates
    mean = estimates.mean(axis=0)
    assert cosine(mean, exact) >= 0.99, (mean, exact)  # measured: 0.9999
    assert 0.9 < np.linalg.norm(mean) / np.linalg.norm(exact) < 1.1  # measured: 0.97
    # No bias beyond the noise: Hotelling's T^2 of the run means against the exact gradient. With
    # two actions a state's two logits' gradients are opposite, so one column holds all of it.
    runs = estimates.reshape(RUNS, MEASURED, N_STATES, N_ACTIONS)[..., 0].mean(axis=1) - exact[:, 0]
    centre, covariance = runs.mean(axis=0), np.cov(runs, rowvar=False)
    t_squared = RUNS * centre @ np.linalg.solve(covariance, centre)
    assert t_squared < chi2.ppf(0.999, N_STATES), t_squared  # measured: 2.3 (weights over all candidates: 31)
    # And not by luck of the noise: one batch alone is far off.
    assert cosine(estimates[0], exact) < 0.9


def one_batch_objective(normalize_advantages: bool, beta: float):
    """One batch of the tabular MDP from fresh resets, and training's objective on it ->
    (gradient of the penalty part, the objective's logged parts, the batch's advantages, zeta_hat^2)."""
    transitions, rewards, phi, mu, theta = make_mdp(jax.random.PRNGKey(7))
    parts = training_parts(transitions, rewards, mu)
    parts = dataclasses.replace(
        parts, config=dataclasses.replace(parts.config, normalize_advantages=normalize_advantages)
    )
    env, f = parts.deployment, similarity(phi)
    reset_key, assess_key, score_key, step_key, draw_key = jax.random.split(jax.random.PRNGKey(3), 5)
    obs, env_state, episodes = fresh_episodes(env, reset_key)
    state = RunnerState(
        policy_params=theta,
        policy_opt=None,
        predictor_params=None,
        predictor_opt=None,
        env_state=env_state,
        obs=obs,
        episodes=episodes,
        buffer=None,
        calibration=None,
        key=draw_key,
        update=jnp.int32(0),
    )
    xi = assessment_returns(assessment_rollouts(parts, theta, assess_key), GAMMA)
    score_rollouts = assessment_rollouts(parts, theta, score_key)
    carry, batch = collect_batch(parts, state, xi, step_key)
    advantages, targets = batch_advantages(parts.config, batch, parts.policy.value(theta, carry.obs))
    penalty = penalty_inputs(
        lambda o: parts.policy.value(theta, o),
        lambda o: jax.vmap(jax.value_and_grad(linear_predictor, argnums=1), in_axes=(0, None))(o @ f, xi),
        batch,
        state.episodes,
        draw_key,
        parts.config.penalty_starts,
        GAMMA,
    )
    objective = lambda p, on: policy_objective(
        parts, p, batch, advantages, targets, penalty, score_rollouts, beta, jnp.bool_(on)
    )
    gradient = jax.grad(lambda p: objective(p, True)[0])(theta) - jax.grad(lambda p: objective(p, False)[0])(theta)
    return gradient, objective(theta, True)[1], advantages, penalty.squared_error


@pytest.fixture(scope="module")
def standardised_and_raw():
    run = jax.jit(one_batch_objective, static_argnums=(0, 1))
    return run(True, 2.5), run(False, 2.5)


def test_standardised_advantages_scale_the_penalty_by_the_same_sigma(standardised_and_raw):
    """Standardising the advantages divides A2C's gradient by sigma_A; the penalty's gradient must
    be divided by the same sigma_A, or beta's trade-off against J would change batch by batch."""
    (standardised, _, advantages, _), (raw, _, _, _) = standardised_and_raw
    sigma = float(np.std(np.asarray(advantages)))
    assert abs(sigma - 1.0) > 0.2, sigma  # a scale that a missing division would show
    assert np.linalg.norm(raw) > 1e-3
    np.testing.assert_allclose(np.asarray(standardised) * sigma, np.asarray(raw), rtol=1e-4, atol=1e-7)


def test_logged_penalty_is_beta_zeta_squared_and_the_surrogate_has_its_own_name(standardised_and_raw):
    """`penalty` is the objective's term beta zeta_hat^2; `penalty_surrogate` is the value whose
    gradient is the penalty's (it is not the penalty)."""
    (_, logged, _, squared_error), _ = standardised_and_raw
    assert float(squared_error) > 0
    np.testing.assert_allclose(float(logged["penalty"]), 2.5 * float(squared_error), rtol=1e-6)
    assert abs(float(logged["penalty_surrogate"]) - float(logged["penalty"])) > 1e-3 * float(logged["penalty"])
