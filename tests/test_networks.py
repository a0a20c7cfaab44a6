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


def appendix_b_forward(params, assess_states, returns, query, num_layers, num_heads):
    """The appendix-B transformer written out in numpy (float64) from its parameters, every token
    through every block: `[k, obs]`, `[k]`, `[obs]` -> the query token's value."""
    p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params)
    dense = lambda name, x: x @ p[name]["kernel"] + p[name]["bias"]

    def layer_norm(name, x):
        centred = x - x.mean(-1, keepdims=True)
        return centred / np.sqrt((centred**2).mean(-1, keepdims=True) + 1e-6) * p[name]["scale"] + p[name]["bias"]

    positions = p["Embed_0"]["embedding"]
    x = np.concatenate(
        [
            dense("Dense_0", assess_states) + positions[:-1],
            dense("Dense_1", returns[:, None]) + positions[:-1],
            dense("Dense_2", query[None]) + positions[-1],
        ]
    )  # [2k + 1, h]
    for layer in range(num_layers):
        attention = p[f"MultiHeadAttention_{layer}"]
        y = layer_norm(f"LayerNorm_{2 * layer}", x)
        q, k, v = (
            np.einsum("th,hnd->tnd", y, attention[n]["kernel"]) + attention[n]["bias"]
            for n in ("query", "key", "value")
        )
        scores = np.einsum("qnd,knd->nqk", q, k) / np.sqrt(q.shape[-1])
        weights = np.exp(scores - scores.max(-1, keepdims=True))
        weights /= weights.sum(-1, keepdims=True)
        mixed = np.einsum("nqk,knd->qnd", weights, v)
        x = x + np.einsum("qnd,ndh->qh", mixed, attention["out"]["kernel"]) + attention["out"]["bias"]
        # flax names the block's outer Dense first: Dense_{3 + 2l} is the second linear map
        hidden = np.maximum(dense(f"Dense_{4 + 2 * layer}", layer_norm(f"LayerNorm_{2 * layer + 1}", x)), 0.0)
        x = x + dense(f"Dense_{3 + 2 * layer}", hidden)
    assert num_heads == q.shape[1]
    return float(dense(f"Dense_{3 + 2 * num_layers}", x[-1])[0])


def test_transformer_predictor_matches_appendix_b_written_out():
    """Shared assessment states embedded once and the last block computed for the query token
    only: the same values as every token through every block, whether the states are given once
    or per element."""
    obs_shape, k, layers = (3, 2), 3, 3
    predictor = TransformerPredictor(num_states=k, observation_shape=obs_shape, num_layers=layers)
    params = predictor.init(jax.random.PRNGKey(0))
    # scale the parameters up so that every block moves the query token's value
    params = jax.tree_util.tree_map(lambda x: x * 3.0, params)
    rng = np.random.default_rng(0)
    assess_obs = rng.normal(size=(k, *obs_shape))
    returns = rng.normal(size=(4, k))
    queries = rng.normal(size=(4, *obs_shape))
    expected = [
        appendix_b_forward(params["params"], assess_obs.reshape(k, -1), r, q.reshape(-1), layers, 4)
        for r, q in zip(returns, queries, strict=True)
    ]
    shared = predictor.batch_values(params, jnp.asarray(assess_obs), jnp.asarray(returns), jnp.asarray(queries))
    per_element = predictor.batch_values(
        params, jnp.broadcast_to(assess_obs, (4, k, *obs_shape)), jnp.asarray(returns), jnp.asarray(queries)
    )
    single = [
        predictor.value(params, jnp.asarray(assess_obs), jnp.asarray(r), jnp.asarray(q))
        for r, q in zip(returns, queries, strict=True)
    ]
    assert np.std(expected) > 0.1  # the returns and the query move the value
    np.testing.assert_allclose(shared, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(per_element, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(single, expected, rtol=1e-4, atol=1e-4)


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


def test_an_action_is_defined_only_where_its_distribution_is_finite():
    """Sampling and argmax act on NaN outputs too; `defined_action` says when they did."""
    from evagate.nets.kinds import defined_action
    from evagate.nets.policy import greedy_probs

    # A deterministic kind's one-hot: a -inf logit masks an action; NaN, +inf or all -inf define none.
    assert greedy_probs(jnp.array([0.0, -jnp.inf])).tolist() == [1.0, 0.0]
    for logits in ([jnp.nan, 0.0], [jnp.inf, 0.0], [-jnp.inf, -jnp.inf]):
        assert np.all(np.isnan(greedy_probs(jnp.array(logits)))), logits

    # A Gaussian whose mean is 3e38 + 3e38 * sign(obs[0]) (through two tanh layers): inf where obs[0] > 0.
    policy = GaussianMLPPolicy(observation_shape=(3,), action_dim=1, hidden=4, layers=2)
    params = jax.tree_util.tree_map(np.array, policy.init(jax.random.PRNGKey(0)))
    layers = params["network"]["params"]
    for name in ("Dense_0", "Dense_2"):  # the actor's hidden layers (the critic's are Dense_1, Dense_3)
        layers[name]["kernel"][:] = 0.0
        layers[name]["kernel"][0, 0] = 100.0
    layers["Dense_4"]["kernel"][:] = 0.0
    layers["Dense_4"]["kernel"][0, 0] = 3e38
    layers["Dense_4"]["bias"][:] = 3e38
    key = jax.random.PRNGKey(1)
    action, defined = defined_action(policy, params, jnp.array([-1.0, 0.0, 0.0]), key)
    assert bool(defined) and np.isfinite(action).all()
    action, defined = defined_action(policy, params, jnp.array([1.0, 0.0, 0.0]), key)
    assert not bool(defined) and np.isinf(action).all()

    # A categorical MLP whose logits are NaN: its sampled action is still a valid index.
    categorical = CategoricalMLPPolicy(observation_shape=(3,), num_actions=2, hidden=4, layers=1)
    params = jax.tree_util.tree_map(np.array, categorical.init(jax.random.PRNGKey(0)))
    params["params"]["Dense_2"]["bias"][:] = [np.inf, np.inf]  # the logits head: inf - inf in the softmax
    action, defined = defined_action(categorical, params, jnp.zeros(3), key)
    assert int(action) in (0, 1) and not bool(defined)
    params["params"]["Dense_2"]["bias"][:] = [0.0, -np.inf]  # a masked action is a defined choice
    assert bool(defined_action(categorical, params, jnp.zeros(3), key)[1])


def test_a_probabilities_output_that_is_no_distribution_defines_no_action():
    """A network whose output is probabilities (`output: probs`) and gives zeros, a negative value
    or a sum off 1 in some state: its action there is undefined, not uniform over clipped zeros."""
    from evagate.nets.kinds import defined_action
    from evagate.nets.layered import LayeredCategoricalPolicy
    from evagate.nets.policy import logits_of_probs

    np.testing.assert_allclose(np.exp(logits_of_probs(jnp.array([0.25, 0.75]))), [0.25, 0.75], rtol=1e-6)
    assert np.isfinite(logits_of_probs(jnp.array([1.0, 0.0]))).all()  # a sure action is a distribution
    for probs in ([0.0, 0.0], [1.5, -0.5], [0.5, 0.4], [jnp.nan, 1.0]):
        assert np.isnan(logits_of_probs(jnp.array(probs))).all(), probs
    # Identity layer: the observation is the output, so obs (0.3, 0.7) is a distribution, (0, 0) none.
    for deterministic in (False, True):
        policy = LayeredCategoricalPolicy(
            observation_shape=(2,), sizes=(2,), activations=("identity",), output="probs", deterministic=deterministic
        )
        params = {"layers": {"0": {"w": jnp.eye(2), "b": jnp.zeros(2)}}}
        key = jax.random.PRNGKey(0)
        assert bool(defined_action(policy, params, jnp.array([0.3, 0.7]), key)[1])
        assert not bool(defined_action(policy, params, jnp.array([0.0, 0.0]), key)[1])
