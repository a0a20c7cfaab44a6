"""policy.py and predictor.py network kinds: shapes, rebuilding from metadata, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evagate.policy import CategoricalMLPPolicy, policy_from_config
from evagate.predictor import TransformerPredictor, predictor_from_config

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


def test_categorical_policy_samples_its_distribution():
    policy = CategoricalMLPPolicy(observation_shape=(2,), num_actions=2, hidden=4)
    params = policy.init(jax.random.PRNGKey(0))
    head = params["params"]["Dense_4"]
    params["params"]["Dense_4"] = {"kernel": jnp.zeros_like(head["kernel"]), "bias": jnp.array([0.0, jnp.log(3.0)])}
    actions = jax.vmap(lambda k: policy.action(params, jnp.zeros(2), k))(jax.random.split(jax.random.PRNGKey(1), 4000))
    assert abs(float(actions.mean()) - 0.75) < 0.03  # P(a = 1) = 3 / (1 + 3)


def test_transformer_predictor_of_appendix_b():
    predictor = TransformerPredictor(num_states=5, observation_shape=OBS)
    params = predictor.init(jax.random.PRNGKey(0))
    assess_obs = jax.random.uniform(jax.random.PRNGKey(1), (5, *OBS))
    returns = jnp.arange(5.0)
    queries = jax.random.uniform(jax.random.PRNGKey(2), (3, *OBS))
    batch = predictor.batch_values(params, jnp.broadcast_to(assess_obs, (3, 5, *OBS)), jnp.tile(returns, (3, 1)), queries)
    single = jax.jit(jax.vmap(lambda q: predictor.value(params, assess_obs, returns, q)))(queries)
    assert batch.shape == (3,)
    np.testing.assert_allclose(batch, single, rtol=1e-5, atol=1e-6)
    # The chain-rule term of Eq. 7 needs dpsi/dg(h_A^i): nonzero for every assessment return.
    grad = jax.jit(jax.grad(lambda g: predictor.value(params, assess_obs, g, queries[0])))(returns)
    assert grad.shape == (5,) and np.all(np.abs(grad) > 0)
    assert predictor_from_config(predictor.kind, predictor.config()) == predictor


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
