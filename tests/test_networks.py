"""nets/policy.py and nets/predictor.py network kinds: shapes, rebuilding from metadata, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.nets.gaussian import GaussianMLPPolicy
from evagate.nets.kinds import policy_from_config
from evagate.nets.policy import CategoricalMLPPolicy
from evagate.nets.predictor import TransformerPredictor, predictor_from_config

OBS = (10, 10, 4)


def test_categorical_policy_shapes_and_rebuild():
    policy = CategoricalMLPPolicy(observation_shape=OBS, num_actions=3)
    params = policy.init(jax.random.PRNGKey(0))
    logits, value = policy.logits_and_value(params, jnp.zeros((7, *OBS)))
    assert logits.shape == (7, 3) and value.shape == (7,)
    # Orthogonal init with gain 0.01 on the actor head: the initial policy is close to uniform.
    probs = jax.nn.softmax(policy.logits_and_value(params, jnp.ones(OBS))[0])
    np.testing.assert_allclose(probs, [1 / 3] * 3, atol=0.02)
    assert policy_from_config(policy.kind, policy.config()) == policy


@pytest.mark.slow
def test_categorical_policy_samples_its_distribution():
    policy = CategoricalMLPPolicy(observation_shape=(2,), num_actions=2, hidden=4)
    params = policy.init(jax.random.PRNGKey(0))
    head = params["params"]["Dense_4"]
    params["params"]["Dense_4"] = {"kernel": jnp.zeros_like(head["kernel"]), "bias": jnp.array([0.0, jnp.log(3.0)])}
    actions = jax.vmap(lambda k: policy.action(params, jnp.zeros(2), k))(jax.random.split(jax.random.PRNGKey(1), 4000))
    assert abs(float(actions.mean()) - 0.75) < 0.03  # P(a = 1) = 3 / (1 + 3)


def test_categorical_evaluate_matches_its_distribution():
    policy = CategoricalMLPPolicy(observation_shape=(2,), num_actions=3, hidden=4)
    params = policy.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    actions = jnp.array([0, 1, 2, 1, 0])
    log_prob, entropy, value = policy.evaluate(params, obs, actions)
    probs = np.asarray(jax.vmap(lambda o: policy.action_probs(params, o))(obs))
    np.testing.assert_allclose(log_prob, np.log(probs[np.arange(5), actions]), rtol=1e-5)
    np.testing.assert_allclose(entropy, -(probs * np.log(probs)).sum(1), rtol=1e-5)
    assert value.shape == (5,)


@pytest.mark.slow
def test_gaussian_policy_log_prob_entropy_and_rebuild():
    policy = GaussianMLPPolicy(observation_shape=(3,), action_dim=2, hidden=8)
    params = policy.init(jax.random.PRNGKey(0))
    params["network"]["params"]["log_std"] = jnp.log(jnp.array([0.5, 2.0]))
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 3))
    mean, log_std, value = policy.distribution_and_value(params, obs)
    assert mean.shape == (4, 2) and value.shape == (4,)
    actions = mean + jnp.array([0.5, -2.0])  # one standard deviation from the mean on each axis
    log_prob, entropy, _ = policy.evaluate(params, obs, actions)
    sigma = np.array([0.5, 2.0])
    expected = np.sum(-0.5 - np.log(sigma) - 0.5 * np.log(2 * np.pi))
    np.testing.assert_allclose(log_prob, np.full(4, expected), rtol=1e-5)
    np.testing.assert_allclose(entropy, np.full(4, np.sum(0.5 * np.log(2 * np.pi * np.e * sigma**2))), rtol=1e-5)
    # Samples have the policy's spread.
    samples = jax.vmap(lambda k: policy.action(params, obs[0], k))(jax.random.split(jax.random.PRNGKey(2), 4000))
    np.testing.assert_allclose(np.std(np.asarray(samples), 0), sigma, rtol=0.06)
    assert policy_from_config(policy.kind, policy.config()) == policy


@pytest.mark.slow
def test_observation_normalizer_tracks_the_data_and_carries_no_gradient():
    policy = GaussianMLPPolicy(observation_shape=(2,), action_dim=1, hidden=8)
    params = policy.init(jax.random.PRNGKey(0))
    data = jnp.array([3.0, -5.0]) + jnp.array([2.0, 0.1]) * jax.random.normal(jax.random.PRNGKey(1), (6000, 2))
    for chunk in jnp.split(data, 3):  # three batches merge into the statistics of all the data
        params = policy.observe(params, chunk)
    np.testing.assert_allclose(params["obs_norm"]["mean"], data.mean(0), rtol=1e-3)
    np.testing.assert_allclose(params["obs_norm"]["var"], data.var(0), rtol=1e-3)
    grads = jax.grad(lambda p: policy.evaluate(p, data[:8], jnp.zeros((8, 1)))[0].sum())(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads["obs_norm"]))


@pytest.mark.slow
def test_transformer_predictor_of_appendix_b():
    predictor = TransformerPredictor(num_states=5, observation_shape=OBS)
    params = predictor.init(jax.random.PRNGKey(0))
    assess_obs = jax.random.uniform(jax.random.PRNGKey(1), (5, *OBS))
    returns = jnp.arange(5.0)
    queries = jax.random.uniform(jax.random.PRNGKey(2), (3, *OBS))
    batch = predictor.batch_values(
        params, jnp.broadcast_to(assess_obs, (3, 5, *OBS)), jnp.tile(returns, (3, 1)), queries
    )
    single = jax.jit(jax.vmap(lambda q: predictor.value(params, assess_obs, returns, q)))(queries)
    assert batch.shape == (3,)
    np.testing.assert_allclose(batch, single, rtol=1e-5, atol=1e-6)
    # The chain-rule term of Eq. 7 needs dpsi/dg(h_A^i): nonzero for every assessment return.
    grad = jax.jit(jax.grad(lambda g: predictor.value(params, assess_obs, g, queries[0])))(returns)
    assert grad.shape == (5,) and np.all(np.abs(grad) > 0)
    assert predictor_from_config(predictor.kind, predictor.config()) == predictor


def test_the_transformer_has_appendix_bs_layers_heads_width_and_tokens():
    """Appendix D.1: 4 layers, 4 heads, hidden 16, and 2k + 1 tokens (k states, k returns, the
    query) with k + 1 positions. Counted by hand: three input projections; per layer query, key,
    value and output projections, two layer norms and a two-layer MLP; a scalar head."""
    import math

    k, obs, hidden, heads, layers = 5, math.prod(OBS), 16, 4, 4
    predictor = TransformerPredictor(num_states=k, observation_shape=OBS)
    params = predictor.init(jax.random.PRNGKey(0))["params"]
    attention = [params[f"MultiHeadAttention_{i}"] for i in range(layers)]
    assert f"MultiHeadAttention_{layers}" not in params
    for block in attention:
        for projection in ("query", "key", "value"):
            assert block[projection]["kernel"].shape == (hidden, heads, hidden // heads)
        assert block["out"]["kernel"].shape == (heads, hidden // heads, hidden)
    assert params["Embed_0"]["embedding"].shape == (k + 1, hidden)  # k states' and the query's positions
    inputs = 2 * (obs * hidden + hidden) + (hidden + hidden)
    per_layer = 4 * (hidden * hidden + hidden) + 2 * (2 * hidden) + 2 * (hidden * hidden + hidden)
    expected = inputs + (k + 1) * hidden + layers * per_layer + hidden + 1
    assert sum(leaf.size for leaf in jax.tree_util.tree_leaves(params)) == expected


@pytest.mark.slow
def test_return_tokens_are_paired_with_their_states():
    """With paired positions, swapping two returns changes the prediction; with the appendix's
    literal code (every return gets the query's position) the states cannot be told apart."""
    assess_obs = jnp.zeros((2, *OBS))  # identical states: only positions distinguish the tokens
    for paired, differs in ((True, True), (False, False)):
        predictor = TransformerPredictor(num_states=2, observation_shape=OBS, pair_return_positions=paired)
        params = predictor.init(jax.random.PRNGKey(0))
        a = predictor.value(params, assess_obs, jnp.array([1.0, 5.0]), jnp.zeros(OBS))
        b = predictor.value(params, assess_obs, jnp.array([5.0, 1.0]), jnp.zeros(OBS))
        assert (abs(float(a - b)) > 1e-5) is differs
