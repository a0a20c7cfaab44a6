"""OPE estimators against exact ground truth on random tabular MDPs.

J comes from backward recursion (`evagate.paper.tabular_mdp`); each claim below is a property of the
estimator that a person can state without running it:
- TIS and PDIS are unbiased: their mean over many datasets is J within its standard error band;
- DR with the exact Q has zero error when transitions and rewards are deterministic, and far
  lower error than PDIS when they are not;
- tabular FQE is the Q of the data's maximum-likelihood MDP, and converges to the exact Q;
- self-normalized estimators have lower variance than their plain forms;
- a bootstrap interval narrows as the data grows (about as 1/sqrt(N));
- trajectories of different lengths give the textbook value (a ragged reference loop).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.ope.bootstrap import percentile_interval
from evagate.ope.doubly_robust import doubly_robust, weighted_doubly_robust
from evagate.ope.fqe import fqe_estimate, fqe_tabular, q_at_taken_actions, state_values
from evagate.ope.importance import (
    per_decision_is,
    step_log_ratios,
    trajectory_is,
    weighted_is,
    weighted_per_decision_is,
)
from evagate.paper.tabular_mdp import exact_value, finite_horizon_q, random_mdp, sample_episodes

S, A, GAMMA, HORIZON = 5, 3, 0.9, 30
DATASETS, EPISODES = 2000, 50


def policies(key, shift: float = 0.6):
    """A behaviour softmax policy and a target near it (bounded importance ratios)."""
    b_key, t_key = jax.random.split(key)
    logits = jax.random.normal(b_key, (S, A))
    return jax.nn.softmax(logits), jax.nn.softmax(logits + shift * jax.random.normal(t_key, (S, A)))


def prepared(episodes, target):
    """Logged episodes -> (log-ratios, rewards, mask, target probs at each logged state [N, T, A])."""
    probs_all = target[episodes["states"]]
    taken = jnp.take_along_axis(probs_all, episodes["actions"][..., None], axis=-1)[..., 0]
    log_ratios = step_log_ratios(jnp.log(taken), jnp.log(episodes["behaviour_probs"]), episodes["mask"])
    return log_ratios, episodes["rewards"], episodes["mask"], probs_all


def estimates_over_datasets(mdp, behaviour, target, q_table_by_time=None, datasets=DATASETS, episodes=EPISODES):
    """Every estimator on `datasets` independent datasets: {name: [datasets]}."""

    def one(key):
        data = sample_episodes(key, mdp, behaviour, episodes)
        log_ratios, rewards, mask, probs_all = prepared(data, target)
        ones = jnp.ones(episodes)
        out = {
            "tis": trajectory_is(log_ratios, rewards, mdp.gamma, ones),
            "wis": weighted_is(log_ratios, rewards, mdp.gamma, ones),
            "pdis": per_decision_is(log_ratios, rewards, mdp.gamma, ones),
            "wpdis": weighted_per_decision_is(log_ratios, rewards, mdp.gamma, ones),
        }
        if q_table_by_time is not None:
            t_index = jnp.arange(mdp.horizon)[None, :]
            q_all = q_table_by_time[t_index, data["states"]]  # Q_t(s_t, .) [N, T, A]
            q_taken = q_at_taken_actions(q_all, data["actions"], mask)
            values = state_values(q_all, probs_all, mask)
            out["dr"] = doubly_robust(log_ratios, rewards, q_taken, values, mdp.gamma, ones)
            out["wdr"] = weighted_doubly_robust(log_ratios, rewards, q_taken, values, mdp.gamma, ones)
        return out

    return {
        k: np.asarray(v) for k, v in jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(1), datasets)).items()
    }


@pytest.fixture(scope="module")
def stochastic():
    key = jax.random.PRNGKey(3)
    mdp = random_mdp(key, S, A, termination=0.15, reward_noise=0.2, gamma=GAMMA, horizon=HORIZON, start_state=0)
    behaviour, target = policies(jax.random.fold_in(key, 1))
    q_exact = finite_horizon_q(mdp, target)
    perturbed = q_exact + 0.3 * jax.random.normal(jax.random.fold_in(key, 2), q_exact.shape)
    return mdp, behaviour, target, float(exact_value(mdp, target)), q_exact, perturbed


@pytest.fixture(scope="module")
def stochastic_estimates(stochastic):
    mdp, behaviour, target, _, q_exact, _ = stochastic
    return estimates_over_datasets(mdp, behaviour, target, q_exact)


@pytest.mark.parametrize("name", ["tis", "pdis", "dr"])
@pytest.mark.slow
def test_unbiased_estimators_average_to_j(stochastic, stochastic_estimates, name):
    j = stochastic[3]
    values = stochastic_estimates[name]
    standard_error = values.std(ddof=1) / np.sqrt(len(values))
    assert abs(values.mean() - j) <= 3 * standard_error, (values.mean(), j, standard_error)
    assert standard_error < 0.05  # the band is narrow enough for the check to mean something


@pytest.mark.slow
def test_dr_with_the_exact_q_is_exact_when_dynamics_are_deterministic():
    key = jax.random.PRNGKey(11)
    mdp = random_mdp(key, S, A, deterministic=True, gamma=GAMMA, horizon=HORIZON, start_state=0)
    behaviour, target = policies(jax.random.fold_in(key, 1))
    j = float(exact_value(mdp, target))
    estimates = estimates_over_datasets(mdp, behaviour, target, finite_horizon_q(mdp, target), datasets=200, episodes=5)
    np.testing.assert_allclose(estimates["dr"], j, atol=1e-4)  # every dataset, even of five episodes
    assert np.abs(estimates["pdis"] - j).mean() > 0.1  # the same data without the model is not exact


@pytest.mark.slow
def test_dr_with_the_exact_q_beats_pdis_when_dynamics_are_stochastic(stochastic, stochastic_estimates):
    j = stochastic[3]
    mse = {name: np.mean((stochastic_estimates[name] - j) ** 2) for name in ("dr", "pdis")}
    assert mse["dr"] < 0.35 * mse["pdis"], mse  # measured: 0.010 against 0.041


@pytest.mark.slow
def test_self_normalized_estimators_have_lower_variance(stochastic):
    mdp, behaviour, target, _, _, perturbed = stochastic
    estimates = estimates_over_datasets(mdp, behaviour, target, perturbed)
    for plain, weighted in (("tis", "wis"), ("pdis", "wpdis"), ("dr", "wdr")):
        assert estimates[weighted].var() < estimates[plain].var(), (
            plain,
            estimates[plain].var(),
            estimates[weighted].var(),
        )


def empirical_q(data, target, gamma):
    """Q_t of the data's maximum-likelihood model at each step t (the mean reward and next-state
    frequencies of the visits of (s, a) at step t; a visit's last step is terminal), by backward
    induction; cells never visited at their step are 0, as FQE leaves them."""
    states, actions = np.asarray(data["states"]), np.asarray(data["actions"])
    rewards, mask = np.asarray(data["rewards"]), np.asarray(data["mask"])
    horizon = states.shape[1]
    counts, reward_sums, moves = np.zeros((horizon, S, A)), np.zeros((horizon, S, A)), np.zeros((horizon, S, A, S))
    for i in range(states.shape[0]):
        length = int(mask[i].sum())
        for t in range(length):
            s, a = states[i, t], actions[i, t]
            counts[t, s, a] += 1
            reward_sums[t, s, a] += rewards[i, t]
            if t + 1 < length:
                moves[t, s, a, states[i, t + 1]] += 1
    visited = np.maximum(counts, 1)
    pi = np.asarray(target)
    q = np.zeros((horizon + 1, S, A))
    for t in reversed(range(horizon)):
        next_values = (pi * q[t + 1]).sum(-1)  # V_{t+1}(s')
        q[t] = (reward_sums[t] + gamma * moves[t] @ next_values) / visited[t]
    return q[:horizon]


def fqe_q(data, target, gamma):
    probs_all = target[data["states"]]
    table, run = fqe_tabular(
        data["states"],
        data["actions"],
        data["rewards"],
        data["mask"],
        probs_all,
        gamma,
        jnp.ones(data["states"].shape[0]),
        S,
    )
    assert bool(run.converged), (int(run.backups), float(run.change))
    return table


@pytest.mark.slow
def test_tabular_fqe_is_the_q_of_the_empirical_mdp(stochastic):
    mdp, behaviour, target = stochastic[:3]
    data = sample_episodes(jax.random.PRNGKey(5), mdp, behaviour, 300)
    np.testing.assert_allclose(
        np.asarray(fqe_q(data, target, mdp.gamma)), empirical_q(data, target, mdp.gamma), atol=1e-4
    )


def test_fqe_reaches_the_whole_horizon_of_long_truncated_episodes():
    """Reward 1 at every step, every episode cut by the horizon T = 1000, gamma 0.99: J is
    (1 - 0.99^1000) / 0.01 = 99.996. A time-independent Q, which reads the cut as a termination,
    gave 60.8 after 100 backups and settled at 90.6."""
    horizon, gamma, episodes = 1000, 0.99, 4
    exact = (1 - gamma**horizon) / (1 - gamma)
    zeros = jnp.zeros((episodes, horizon), jnp.int32)
    table, run = fqe_tabular(
        zeros,
        zeros,
        jnp.ones((episodes, horizon)),
        jnp.ones((episodes, horizon), bool),
        jnp.ones((episodes, horizon, 1)),
        gamma,
        jnp.ones(episodes),
        1,
    )
    assert abs(float(table[0, 0, 0]) - exact) < 0.01 * exact, float(table[0, 0, 0])
    assert bool(run.converged) and horizon <= int(run.backups) <= 2 * horizon
    # Q_t is the return of the T - t steps left
    np.testing.assert_allclose(table[:, 0, 0], (1 - gamma ** (horizon - np.arange(horizon))) / (1 - gamma), rtol=1e-4)


@pytest.mark.slow
def test_fqe_at_horizon_1000_is_within_1_percent_of_j_on_epsilon_uniform_data():
    """4 states on a ring (action 0 moves on, action 1 stays), deterministic rewards, no
    termination, gamma 0.99, episodes cut at T = 1000, logged by pi_b = 0.7 pi + 0.3 / A (the
    logger's mixture). pi keeps every state occupied at every step, so each (t, s, a) is visited
    and FQE's J is the exact J (a backward recursion in numpy here) to float rounding, far inside
    1%. (A time-indexed table cannot extrapolate to a (t, s, a) the data never visit: where pi_b
    leaves a state pi stays in, late steps are unvisited and their Q stays 0.) FQE stopped at 100
    backups holds 63% of the discounted mass."""
    from evagate.ope.collect import mixed_with_uniform_probs
    from evagate.paper.tabular_mdp import TabularMDP

    rng = np.random.default_rng(11)
    states, actions, horizon, gamma = 4, 2, 1000, 0.99
    moves = np.zeros((states, actions, states))
    moves[np.arange(states), 0, (np.arange(states) + 1) % states] = 1.0
    moves[np.arange(states), 1, np.arange(states)] = 1.0
    rewards_sa = rng.uniform(-1.0, 1.0, (states, actions))
    stay = rng.uniform(0.2, 0.8, states)
    pi = np.stack([1.0 - stay, stay], axis=1)
    mdp = TabularMDP(
        jnp.asarray(moves, jnp.float32),
        jnp.asarray(rewards_sa, jnp.float32),
        jnp.asarray(np.eye(states)[0], jnp.float32),
        gamma,
        horizon,
    )
    target = jnp.asarray(pi, jnp.float32)
    value = np.zeros(states)
    for _ in range(horizon):  # V_t = sum_a pi (r + gamma P V_{t+1}), from V_T = 0
        value = (pi * (rewards_sa + gamma * moves @ value)).sum(-1)
    exact = value[0]
    data = sample_episodes(jax.random.PRNGKey(12), mdp, mixed_with_uniform_probs(target, 0.3), 400)
    probs_all = target[data["states"]]
    table, run = fqe_tabular(
        data["states"],
        data["actions"],
        data["rewards"],
        data["mask"],
        probs_all,
        gamma,
        jnp.ones(400),
        states,
    )
    estimate = float(
        fqe_estimate(table[0][data["states"][:, :1]], probs_all[:, :1], data["mask"][:, :1], jnp.ones(400))
    )
    assert abs(estimate - exact) < 0.01 * abs(exact), (estimate, exact)
    assert bool(run.converged) and horizon <= int(run.backups) <= 2 * horizon, (int(run.backups), float(run.change))


@pytest.mark.slow
def test_tabular_fqe_converges_to_the_exact_q():
    key = jax.random.PRNGKey(4)
    mdp = random_mdp(key, S, A, termination=0.3, reward_noise=0.5, gamma=GAMMA, horizon=60)
    behaviour, target = policies(jax.random.fold_in(key, 1))
    exact = np.asarray(finite_horizon_q(mdp, target)[0])  # Q_0: every (s, a) is visited at step 0
    errors = [
        np.abs(
            np.asarray(fqe_q(sample_episodes(jax.random.PRNGKey(n), mdp, behaviour, n), target, GAMMA))[0] - exact
        ).max()
        for n in (100, 1000, 10000)
    ]
    assert errors[0] > errors[1] > errors[2], errors
    assert errors[2] < 0.05, errors


@pytest.mark.slow
def test_bootstrap_interval_narrows_as_data_grows(stochastic):
    mdp, behaviour, target, j = stochastic[:4]
    widths = []
    for n in (50, 200, 800):
        log_ratios, rewards, mask, _ = prepared(sample_episodes(jax.random.PRNGKey(n), mdp, behaviour, n), target)
        estimator = jax.jit(functools.partial(per_decision_is, log_ratios, rewards, mdp.gamma))
        interval = percentile_interval(estimator, n, jax.random.PRNGKey(0), resamples=1000)
        assert interval.low <= interval.estimate <= interval.high
        widths.append(interval.high - interval.low)
    assert widths[0] > widths[1] > widths[2], widths
    assert 2.5 < widths[0] / widths[2] < 6.0, widths  # 1/sqrt(N) predicts 4


def ragged_reference(trajectories, gamma):
    """TIS, WIS, PDIS, WPDIS, DR and WDR by plain loops over lists of (reward, rho, q, v) of their
    own lengths. An ended trajectory keeps its last weight in the per-step normalizers and adds 0."""
    n = len(trajectories)
    tis = pdis = dr = 0.0
    longest = max(len(tr) for tr in trajectories)
    step_num, step_den = np.zeros(longest), np.zeros(longest)
    wis_num = wis_den = 0.0
    for tr in trajectories:
        w, ret, trajectory_pdis = 1.0, 0.0, 0.0
        dr_i = tr[0][3]
        for t, (r, rho, q, _) in enumerate(tr):
            w *= rho
            ret += gamma**t * r
            trajectory_pdis += gamma**t * w * r
            v_next = tr[t + 1][3] if t + 1 < len(tr) else 0.0
            dr_i += gamma**t * w * (r + gamma * v_next - q)
        for t in range(longest):  # an ended trajectory keeps its last weight in WPDIS's normalizer
            w_t = np.prod([rho for _, rho, _, _ in tr[: t + 1]])
            step_num[t] += w_t * (tr[t][0] if t < len(tr) else 0.0)
            step_den[t] += w_t
        tis += w * ret / n
        wis_num, wis_den = wis_num + w * ret, wis_den + w
        pdis += trajectory_pdis / n
        dr += dr_i / n
    wpdis = sum(gamma**t * step_num[t] / step_den[t] for t in range(longest))
    # WDR: sum_t gamma^t sum_i [u_t^i (r_t^i - q_t^i) + u_{t-1}^i v_t^i], u the normalized w, u_{-1} = 1/n
    weight = lambda tr, t: np.prod([rho for _, rho, _, _ in tr[: t + 1]])
    at = lambda tr, t, k: tr[t][k] if t < len(tr) else 0.0
    wdr, previous = 0.0, np.full(n, 1.0 / n)
    for t in range(longest):
        w_t = np.array([weight(tr, t) for tr in trajectories])
        u_t = w_t / w_t.sum()
        wdr += gamma**t * sum(
            u_t[i] * (at(tr, t, 0) - at(tr, t, 2)) + previous[i] * at(tr, t, 3) for i, tr in enumerate(trajectories)
        )
        previous = u_t
    return {"tis": tis, "wis": wis_num / wis_den, "pdis": pdis, "wpdis": wpdis, "dr": dr, "wdr": wdr}


@pytest.mark.parametrize("padding", [0, 7])
def test_trajectories_of_different_lengths(padding):
    rng = np.random.default_rng(0)
    lengths = [1, 4, 9, 2, 6]
    trajectories = [
        [(rng.normal(), rng.uniform(0.2, 2.0), rng.normal(), rng.normal()) for _ in range(length)] for length in lengths
    ]
    width = max(lengths) + padding
    arrays = np.zeros((4, len(lengths), width))
    mask = np.zeros((len(lengths), width), bool)
    for i, tr in enumerate(trajectories):
        mask[i, : len(tr)] = True
        arrays[:, i, : len(tr)] = np.asarray(tr).T
    rewards, rho, q, v = (jnp.asarray(a, jnp.float32) for a in arrays)
    log_ratios = step_log_ratios(jnp.log(rho), jnp.zeros_like(rho), jnp.asarray(mask))  # rho given as pi / 1
    ones = jnp.ones(len(lengths))
    got = {
        "tis": trajectory_is(log_ratios, rewards, 0.95, ones),
        "wis": weighted_is(log_ratios, rewards, 0.95, ones),
        "pdis": per_decision_is(log_ratios, rewards, 0.95, ones),
        "wpdis": weighted_per_decision_is(log_ratios, rewards, 0.95, ones),
        "dr": doubly_robust(log_ratios, rewards, q, v, 0.95, ones),
        "wdr": weighted_doubly_robust(log_ratios, rewards, q, v, 0.95, ones),
    }
    expected = ragged_reference(trajectories, 0.95)
    for name, value in got.items():
        np.testing.assert_allclose(float(value), expected[name], rtol=1e-5, err_msg=name)


@pytest.mark.slow
def test_fqe_estimate_matches_the_exact_value_with_plenty_of_data():
    key = jax.random.PRNGKey(8)
    mdp = random_mdp(key, S, A, termination=0.3, gamma=GAMMA, horizon=60)
    behaviour, target = policies(jax.random.fold_in(key, 1))
    data = sample_episodes(jax.random.PRNGKey(9), mdp, behaviour, 20000)
    q = fqe_q(data, target, GAMMA)
    probs_all = target[data["states"]]
    q_all = q[jnp.arange(data["states"].shape[1])[None, :], data["states"]]  # Q_t(s_t, .)
    estimate = fqe_estimate(q_all, probs_all, data["mask"], jnp.ones(20000))
    assert abs(float(estimate) - float(exact_value(mdp, target))) < 0.03


@pytest.mark.slow
def test_fqe_with_continuous_actions_learns_q_of_s_and_a():
    """One-step episodes, r = -a^2, behaviour uniform on [-1, 1]; the evaluated policy is
    N(0.5, 0.1^2), so J = -(0.5^2 + 0.1^2) = -0.26. FQE's Q(s, a) network must learn the reward's
    dependence on the action, and V(s) averages it over actions drawn from the evaluated policy."""
    from evagate.ope.fqe import FQEConfig, fqe_mlp

    n = 1024
    key_b, key_pi, key_fit = jax.random.split(jax.random.PRNGKey(0), 3)
    actions = jax.random.uniform(key_b, (n, 1, 1), minval=-1.0, maxval=1.0)
    obs = jnp.zeros((n, 1, 2))
    rewards = -(actions[..., 0] ** 2)
    mask = jnp.ones((n, 1), bool)
    candidates = 0.5 + 0.1 * jax.random.normal(key_pi, (n, 1, 4, 1))
    weights = jnp.full((n, 1, 4), 0.25)
    fitted = fqe_mlp(
        obs,
        actions,
        rewards,
        mask,
        weights,
        0.99,
        jnp.ones(n),
        key_fit,
        FQEConfig(min_backups=2, max_backups=2, fit_steps=400, minibatch=256, lr=3e-3),
        candidates,
    )
    estimate = fqe_estimate(fitted.at_candidates(obs), weights, mask, jnp.ones(n))
    assert abs(float(estimate) + 0.26) < 0.03, float(estimate)
    # Q at the logged actions follows the reward.
    np.testing.assert_allclose(fitted.at_actions(obs, actions), rewards, atol=0.06)


@pytest.mark.parametrize("ratio", [1.2, 0.8])
def test_importance_weights_of_long_episodes_neither_overflow_nor_underflow(ratio):
    """Two 1000-step trajectories of one ratio at every step (1.2^1000 = 1.5e79 is past float32's
    largest number, 0.8^1000 = 1.2e-97 below its smallest), the second with twice the first's
    ratio at step 0, and rewards 1 and 3 at step 0 only (gamma 1). Self-normalized, the weights
    are 1 : 2, so WIS = WPDIS = WDR (Q = 0) = (1 + 2 * 3) / 3; PDIS = (ratio * 1 + 2 ratio * 3) / 2."""
    t = 1000
    ratios = np.stack([np.full(t, ratio), np.full(t, ratio)])
    ratios[1, 0] = 2 * ratio
    log_ratios = jnp.asarray(np.log(ratios), jnp.float32)
    rewards = jnp.zeros((2, t)).at[:, 0].set(jnp.array([1.0, 3.0]))
    ones, zeros = jnp.ones(2), jnp.zeros((2, t))
    for value in (
        weighted_is(log_ratios, rewards, 1.0, ones),
        weighted_per_decision_is(log_ratios, rewards, 1.0, ones),
        weighted_doubly_robust(log_ratios, rewards, zeros, zeros, 1.0, ones),
    ):
        assert float(value) == pytest.approx(7.0 / 3.0, rel=1e-5)
    assert float(per_decision_is(log_ratios, rewards, 1.0, ones)) == pytest.approx(3.5 * ratio, rel=1e-5)
    assert float(doubly_robust(log_ratios, rewards, zeros, zeros, 1.0, ones)) == pytest.approx(3.5 * ratio, rel=1e-5)


@pytest.mark.parametrize("log_ratio", [100.0, -110.0])
def test_one_steps_density_ratio_past_float32s_range_keeps_the_estimates_finite(log_ratio):
    """Continuous actions: log pi - log pi_b of one step can be past exp's float32 range (e^88.7)
    on its own, e.g. a narrow Gaussian target on a wide behaviour's action. Trajectory 1 has that
    log-ratio at step 0 and trajectory 2 has 0 there; the next step's log-ratio is 0 for both;
    returns 1 and 3 (gamma 1). WIS = WPDIS = WDR (Q = 0) put all the weight on trajectory 1
    (log_ratio > 0) or 2 (< 0): 1 or 3; PDIS = e^log_ratio / 2 + 3 / 2, finite only where that is."""
    log_target = jnp.array([[log_ratio - 5.0, -2.0], [-5.0, -2.0]], jnp.float32)  # log densities
    log_behaviour = jnp.array([[-5.0, -2.0], [-5.0, -2.0]], jnp.float32)
    log_ratios = step_log_ratios(log_target, log_behaviour, jnp.ones((2, 2), bool))
    rewards = jnp.array([[1.0, 0.0], [3.0, 0.0]])
    ones, zeros = jnp.ones(2), jnp.zeros((2, 2))
    expected = 1.0 if log_ratio > 0 else 3.0
    for value in (
        weighted_is(log_ratios, rewards, 1.0, ones),
        weighted_per_decision_is(log_ratios, rewards, 1.0, ones),
        weighted_doubly_robust(log_ratios, rewards, zeros, zeros, 1.0, ones),
    ):
        assert float(value) == pytest.approx(expected, rel=1e-6)
    if log_ratio < 0:
        assert float(per_decision_is(log_ratios, rewards, 1.0, ones)) == pytest.approx(1.5, rel=1e-6)


def test_undefined_resamples_are_left_out_of_the_interval_and_counted():
    from evagate.ope.bootstrap import interval_from_resamples

    values = np.array([1.0, np.nan, 2.0, 3.0, np.inf, 4.0, 5.0])
    interval = interval_from_resamples(3.0, values, 0.5)
    assert (interval.resamples, interval.undefined) == (5, 2)
    assert (interval.low, interval.high) == (2.0, 4.0)  # the quartiles of 1..5


@pytest.mark.parametrize("epsilon", [0.3, 1.0])
def test_the_epsilon_uniform_behaviour_density_integrates_to_one(epsilon):
    """`evagate log --epsilon` on continuous actions: the behaviour's log-density, exponentiated and
    integrated on a grid (2-D, a Gaussian N((0.3, -1.4), diag(0.5, 0.8)^2) mixed with U[-1, 1]^2),
    is 1; its mass inside the box is (1 - eps) P_N(box) + eps, with P_N from the normal CDF."""
    from scipy.stats import norm

    from evagate.ope.collect import mixed_with_uniform_log_density

    mean, std = np.array([0.3, -1.4]), np.array([0.5, 0.8])
    edges = np.linspace(-8.0, 8.0, 1601)
    centres = (edges[:-1] + edges[1:]) / 2
    cell = (edges[1] - edges[0]) ** 2
    grid = np.stack(np.meshgrid(centres, centres, indexing="ij"), axis=-1).reshape(-1, 2)
    log_policy = norm.logpdf(grid, mean, std).sum(-1)
    density = np.exp(
        np.asarray(
            jax.vmap(lambda lp, a: mixed_with_uniform_log_density(lp, a, epsilon))(
                jnp.asarray(log_policy, jnp.float32), jnp.asarray(grid, jnp.float32)
            )
        ),
        dtype=np.float64,
    )
    assert density.sum() * cell == pytest.approx(1.0, abs=2e-3)
    inside = np.all(np.abs(grid) <= 1.0, axis=-1)
    box = np.prod(norm.cdf(1.0, mean, std) - norm.cdf(-1.0, mean, std))
    assert density[inside].sum() * cell == pytest.approx((1 - epsilon) * box + epsilon, abs=3e-3)


def test_percentile_and_basic_intervals_are_scipys_on_the_same_resamples():
    """scipy.stats.bootstrap draws the resamples (of trajectory indices); the estimator sees each
    as multiplicities, as evagate's bootstrap does, so both intervals come from the same values."""
    from scipy.stats import bootstrap

    from evagate.ope.bootstrap import interval_from_resamples

    rng = np.random.default_rng(0)
    returns = rng.exponential(2.0, 40)  # skewed: the basic interval differs from the percentile one
    estimator = lambda indices, axis=-1: np.mean(returns[np.asarray(indices, int)], axis=axis)
    indices = np.arange(len(returns))
    for method, bounds in (("percentile", ("low", "high")), ("basic", ("basic_low", "basic_high"))):
        result = bootstrap(
            (indices,), estimator, n_resamples=999, confidence_level=0.9, method=method, random_state=1, vectorized=True
        )
        ours = interval_from_resamples(float(returns.mean()), result.bootstrap_distribution, 0.9)
        np.testing.assert_allclose(
            [getattr(ours, b) for b in bounds],
            [result.confidence_interval.low, result.confidence_interval.high],
            rtol=1e-12,
            err_msg=method,
        )


def test_every_estimator_is_exact_in_expectation_on_epsilon_uniform_data():
    """`evagate log --epsilon 0.3` on a tabular MDP: every trajectory the behaviour
    pi_b = 0.7 pi + 0.3 / A can log (3 steps, 2 actions, stochastic moves, an absorbing state that
    ends some early), each weighted by its probability under pi_b. In expectation TIS, PDIS and DR
    (any Q) equal J and the self-normalized forms' weights sum to 1, so all six are J exactly. J is
    from enumerating the same trajectories under pi; pi_b's probabilities by hand, while the
    ratios use the density the logger records. A wrong pi_b, ratio, discount or mask moves them."""
    import itertools

    from evagate.ope.collect import mixed_with_uniform_probs

    rng = np.random.default_rng(7)
    states, actions, horizon, gamma, epsilon = 3, 2, 3, 0.9, 0.3  # state 2 is absorbing: the episode ends
    moves = rng.dirichlet(np.ones(states), size=(states, actions))  # [s, a, s']
    rewards_sa = rng.normal(size=(states, actions))
    target = rng.dirichlet(np.ones(actions), size=states)  # pi(a | s)
    q_any = rng.normal(size=(horizon, states, actions))  # DR is unbiased whatever its model
    recorded = np.asarray(mixed_with_uniform_probs(jnp.asarray(target, jnp.float32), epsilon), np.float64)

    rows, j = [], 0.0  # one row per trajectory: (prob under pi_b, states, actions, rewards)
    for steps in itertools.product(itertools.product(range(actions), range(states)), repeat=horizon):
        s, p_b, p_pi, taken = 0, 1.0, 1.0, []
        for a, s_next in steps:
            taken.append((s, a))
            p_b *= ((1 - epsilon) * target[s, a] + epsilon / actions) * moves[s, a, s_next]
            p_pi *= target[s, a] * moves[s, a, s_next]
            s = s_next
            if s == states - 1:
                break
        if len(taken) < horizon and steps[len(taken) :] != tuple((0, 0) for _ in steps[len(taken) :]):
            continue  # an ended trajectory is counted once (its unused steps fixed at (0, 0))
        g = sum(gamma**t * rewards_sa[s_t, a_t] for t, (s_t, a_t) in enumerate(taken))
        j += p_pi * g
        rows.append((p_b, taken))
    assert sum(p for p, _ in rows) == pytest.approx(1.0, abs=1e-9)  # the enumeration is complete

    n = len(rows)
    mask = np.zeros((n, horizon), bool)
    log_pi, log_b, rewards, q_taken, values = (np.zeros((n, horizon)) for _ in range(5))
    for i, (_, taken) in enumerate(rows):
        for t, (s_t, a_t) in enumerate(taken):
            mask[i, t] = True
            log_pi[i, t], log_b[i, t] = np.log(target[s_t, a_t]), np.log(recorded[s_t, a_t])
            rewards[i, t], q_taken[i, t] = rewards_sa[s_t, a_t], q_any[t, s_t, a_t]
            values[i, t] = target[s_t] @ q_any[t, s_t]
    as32 = lambda x: jnp.asarray(x, jnp.float32)
    log_ratios = step_log_ratios(as32(log_pi), as32(log_b), jnp.asarray(mask))
    probs = as32([p for p, _ in rows])
    got = {
        "tis": trajectory_is(log_ratios, as32(rewards), gamma, probs),
        "wis": weighted_is(log_ratios, as32(rewards), gamma, probs),
        "pdis": per_decision_is(log_ratios, as32(rewards), gamma, probs),
        "wpdis": weighted_per_decision_is(log_ratios, as32(rewards), gamma, probs),
        "dr": doubly_robust(log_ratios, as32(rewards), as32(q_taken), as32(values), gamma, probs),
        "wdr": weighted_doubly_robust(log_ratios, as32(rewards), as32(q_taken), as32(values), gamma, probs),
    }
    for name, value in got.items():
        assert float(value) == pytest.approx(j, abs=2e-5), (name, float(value), j)
