"""Value predictors psi(s_D; Xi_A): a deployment value from the assessment behaviour.

Every kind answers `value(params, assess_obs [k, obs], assess_returns [k], query_obs [obs]) -> []`
and is rebuilt from `kind` + `config` (bundle metadata) alone.

- `linear` (Eq. 51): J_hat = b + sum_i w_i g(h_A^i). It ignores the query state, so it predicts a
  policy's value; `fit_linear` gives the minimum-norm least-squares weights (Eq. 53).
- `transformer` (appendix B, Fig. 1): tokens for the k assessment start-states, their returns and
  the query state, with positional embeddings, through pre-norm self-attention blocks; the query
  token's output is the value.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from typing import Any, Protocol, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class Predictor(Protocol):
    @property
    def kind(self) -> str: ...

    def __hash__(self) -> int: ...  # compiled predictions are cached per predictor

    def config(self) -> dict[str, Any]: ...

    def value(
        self,
        params: dict[str, jax.Array],
        assess_obs: jax.Array,
        assess_returns: jax.Array,
        query_obs: jax.Array,
        fingerprint: jax.Array | None = None,
    ) -> jax.Array: ...


@dataclass(frozen=True)
class LinearPredictor:
    """Eq. 51: V_hat = b + w . g(h_A), the same for every query state. With `fingerprint_size` F > 0
    (a white-box policy's action distribution at the assessment start states, flattened), also
    + v . fingerprint: what the policy would do there, beside what its rollouts returned."""

    num_states: int
    intercept: bool = False
    fingerprint_size: int = 0
    kind: str = "linear"

    def config(self) -> dict[str, Any]:
        config = asdict(self)
        config.pop("kind")
        if not self.fingerprint_size:  # absent at 0: bundles fitted before it existed keep their hash
            config.pop("fingerprint_size")
        return config

    def value(self, params, assess_obs, assess_returns, query_obs, fingerprint=None) -> jax.Array:
        """assess_returns `[k]` (and fingerprint `[k, ...]`) -> scalar."""
        assert assess_returns.shape == (self.num_states,), assess_returns.shape
        value = params["b"] + params["w"] @ assess_returns
        if self.fingerprint_size:
            flat = jnp.reshape(fingerprint, (-1,))
            assert flat.shape == (self.fingerprint_size,), flat.shape
            value = value + params["v"] @ flat
        return value


def fit_linear(assess_returns: jax.Array, values: jax.Array, intercept: bool = False) -> dict[str, jax.Array]:
    """Minimum-norm least squares of `values [n]` on `assess_returns [n, k]` (Eq. 51-53).

    Without an intercept, three policies with returns (1, 1, 1) and value 1 give w = (1/3, 1/3, 1/3).
    """
    n, k = assess_returns.shape
    assert values.shape == (n,), values.shape
    design = jnp.concatenate([jnp.ones((n, 1)), assess_returns], axis=1) if intercept else assess_returns
    # lstsq solves through the SVD, so an under-determined system gets its minimum-norm solution.
    solution = jnp.linalg.lstsq(design, values)[0]
    if intercept:
        return {"b": solution[0], "w": solution[1:]}
    return {"b": jnp.zeros((), dtype=solution.dtype), "w": solution}


class PredictabilityTransformer(nn.Module):
    """Appendix B: `([B, k, obs] or [k, obs], [B, k], [B, obs]) -> [B]`.

    `pair_return_positions`: the appendix's code adds the *last* positional embedding to every
    return token (the query's), so the network cannot tell which return belongs to which start
    state. By default each return gets its state's embedding instead; False reproduces the
    appendix literally.

    Two exact savings, same parameters and the same values to float rounding: assessment states
    given once as `[k, obs]` (training's case: every element shares the stored start states) are
    embedded once, not per element; and the last block computes only the query token, the one
    the output reads (its attention still reads every token's keys and values)."""

    num_heads: int
    hidden_dim: int
    num_layers: int
    pair_return_positions: bool = True

    @nn.compact
    def __call__(self, assess_states: jax.Array, assess_returns: jax.Array, query_state: jax.Array) -> jax.Array:
        batch, k = assess_returns.shape
        obs = query_state.shape[-1]
        assert assess_states.shape in ((batch, k, obs), (k, obs)), assess_states.shape
        assert query_state.shape == (batch, obs), query_state.shape
        h = self.hidden_dim
        state_tokens = nn.Dense(h)(assess_states)  # [B, k, h] or, shared, [k, h]
        return_tokens = nn.Dense(h)(assess_returns[..., None])  # [B, k, h]
        query_token = nn.Dense(h)(query_state[:, None, :])  # [B, 1, h]
        positions = nn.Embed(num_embeddings=k + 1, features=h)(jnp.arange(k + 1))  # [k + 1, h]
        state_tokens = jnp.broadcast_to(state_tokens + positions[:-1], (batch, k, h))
        return_tokens = return_tokens + (positions[:-1] if self.pair_return_positions else positions[-1])
        query_token = query_token + positions[-1]
        x = jnp.concatenate([state_tokens, return_tokens, query_token], axis=1)  # [B, 2k + 1, h]
        for layer in range(self.num_layers):
            normed = nn.LayerNorm()(x)
            attention = nn.MultiHeadAttention(num_heads=self.num_heads, qkv_features=h)
            if layer == self.num_layers - 1:  # only the query token's output is read
                x = x[:, -1:, :]
                y = attention(normed[:, -1:, :], normed)
            else:
                y = attention(normed)
            x = x + y
            y = nn.Dense(h)(nn.relu(nn.Dense(h)(nn.LayerNorm()(x))))
            x = x + y
        return jnp.squeeze(nn.Dense(1)(x[:, -1, :]), -1)  # the query token -> [B]


@dataclass(frozen=True)
class TransformerPredictor:
    """psi(s_D; Xi_A) of section 3.2 with the sizes of appendix D (4 layers, 4 heads, hidden 16)."""

    num_states: int
    observation_shape: tuple[int, ...]
    num_heads: int = 4
    hidden_dim: int = 16
    num_layers: int = 4
    pair_return_positions: bool = True
    kind: str = "transformer"

    def __post_init__(self):
        object.__setattr__(self, "observation_shape", tuple(self.observation_shape))  # JSON gives lists

    @property
    def network(self) -> PredictabilityTransformer:
        return PredictabilityTransformer(self.num_heads, self.hidden_dim, self.num_layers, self.pair_return_positions)

    def config(self) -> dict[str, Any]:
        config = asdict(self)
        config.pop("kind")
        config["observation_shape"] = list(self.observation_shape)
        return config

    def init(self, key: jax.Array) -> dict[str, Any]:
        obs = int(np.prod(self.observation_shape))
        variables = self.network.init(
            key, jnp.zeros((1, self.num_states, obs)), jnp.zeros((1, self.num_states)), jnp.zeros((1, obs))
        )
        return cast(dict[str, Any], variables)  # flax returns a plain dict

    def batch_values(self, params, assess_obs, assess_returns, query_obs) -> jax.Array:
        """`[B, k, *obs]` (or `[k, *obs]`, the same states for every element), `[B, k]`, `[B, *obs]`
        -> `[B]`: the batched form training regresses (Eq. 44)."""
        batch = query_obs.shape[0]
        flat = lambda x, lead: x.reshape((*lead, -1)).astype(jnp.float32)
        shared = assess_obs.ndim == 1 + len(self.observation_shape)
        states = flat(assess_obs, (self.num_states,) if shared else (batch, self.num_states))
        values = self.network.apply(params, states, assess_returns, flat(query_obs, (batch,)))
        return cast(jax.Array, values)

    def value(self, params, assess_obs, assess_returns, query_obs, fingerprint=None) -> jax.Array:
        """`[k, *obs]`, `[k]`, `[*obs]` -> scalar (a black-box predictor: the fingerprint is unused)."""
        return self.batch_values(params, assess_obs, assess_returns[None], query_obs[None])[0]


FINGERPRINT_KINDS = ("probabilities", "moments")


def moments_summary(fingerprint: jax.Array) -> jax.Array:
    """Statistics of a Gaussian policy's action mean and standard deviation at the k assessment
    start states `[k, 2A]` (`evagate.nets.kinds.action_fingerprint`): per state the root-mean-square
    action mean and the mean log standard deviation, and over all states their means. -> `[2k + 2]`"""
    mean, std = jnp.split(fingerprint, 2, axis=-1)
    magnitude = jnp.sqrt(jnp.mean(mean**2, axis=-1))
    log_std = jnp.mean(jnp.log(jnp.clip(std, 1e-8, None)), axis=-1)
    return jnp.concatenate([magnitude, log_std, jnp.stack([magnitude.mean(), log_std.mean()])])


def fingerprint_summary(fingerprint: jax.Array, kind: str = "probabilities") -> jax.Array:
    if kind == "moments":
        return moments_summary(fingerprint)
    return probability_fingerprint_summary(fingerprint)


def probability_fingerprint_summary(fingerprint: jax.Array) -> jax.Array:
    """Statistics of a discrete policy's action probabilities at the k assessment start states
    `[k, A]` that do not depend on which action is which (so they carry over between training
    runs that learnt different but equally good actions): per state its entropy, largest and
    smallest probability, and over all states the largest mean probability of one action (a
    favoured action) and the mean entropy. -> `[3k + 2]`"""
    p = jnp.clip(fingerprint, 1e-8, 1.0)
    entropy = -jnp.sum(p * jnp.log(p), axis=-1)
    return jnp.concatenate([entropy, p.max(axis=-1), p.min(axis=-1), jnp.stack([p.mean(axis=0).max(), entropy.mean()])])


@dataclass(frozen=True)
class NeighboursPredictor:
    """A nonparametric predictor: V_hat = the mean Monte Carlo J of the `neighbours` fitted
    policies nearest to the candidate in standardized behaviour features (its assessment returns
    and, with `fingerprint_size` > 0, the `fingerprint_summary` of its action probabilities). It
    predicts a policy's value, the same for every query state. Parameters: the fitted policies'
    features `[n, d]` and values `[n]`, and the features' mean and scale `[d]`."""

    num_states: int
    neighbours: int = 5
    fingerprint_size: int = 0
    fingerprint_kind: str = "probabilities"  # or "moments": a Gaussian policy's action mean and std
    kind: str = "neighbours"

    def __post_init__(self):
        if self.fingerprint_kind not in FINGERPRINT_KINDS:
            raise TypeError(f"fingerprint_kind must be one of {FINGERPRINT_KINDS}")

    def config(self) -> dict[str, Any]:
        config = asdict(self)
        config.pop("kind")
        if self.fingerprint_kind == "probabilities":  # absent at its default: earlier bundles keep their hash
            config.pop("fingerprint_kind")
        return config

    def features(self, assess_returns: jax.Array, fingerprint=None) -> jax.Array:
        assert assess_returns.shape == (self.num_states,), assess_returns.shape
        if not self.fingerprint_size:
            return assess_returns
        probs = jnp.reshape(fingerprint, (self.num_states, -1))
        assert probs.size == self.fingerprint_size, probs.shape
        return jnp.concatenate([assess_returns, fingerprint_summary(probs, self.fingerprint_kind)])

    def value(self, params, assess_obs, assess_returns, query_obs, fingerprint=None) -> jax.Array:
        x = (self.features(assess_returns, fingerprint) - params["mean"]) / params["scale"]
        fitted = (params["features"] - params["mean"]) / params["scale"]
        distances = jnp.mean((fitted - x) ** 2, axis=-1)
        _, nearest = jax.lax.top_k(-distances, self.neighbours)
        return jnp.mean(params["values"][nearest])


PREDICTOR_KINDS = {"linear": LinearPredictor, "transformer": TransformerPredictor, "neighbours": NeighboursPredictor}


def predictor_from_config(kind: str, config: dict[str, Any]) -> Predictor:
    """Rebuild a predictor from its metadata. Raises KeyError / TypeError on an unknown kind or config."""
    return PREDICTOR_KINDS[kind](**config)


def uses_fingerprint(predictor: Predictor) -> bool:
    """Whether the predictor reads the policy's action fingerprint (a white-box input)."""
    return bool(getattr(predictor, "fingerprint_size", 0))


def predicted_values(
    predictor: Predictor, params, assess_obs, assess_returns, query_obs, fingerprint=None
) -> jax.Array:
    """V_hat for each query state: query_obs `[N, obs]` -> `[N]` (J_hat is their mean)."""
    return jax.vmap(lambda q: predictor.value(params, assess_obs, assess_returns, q, fingerprint))(query_obs)


@functools.cache
def predicted_values_fn(predictor: Predictor):
    """Jitted `predicted_values` for one predictor kind (a transformer is slow op by op)."""
    return jax.jit(
        lambda params, assess_obs, assess_returns, query_obs, fingerprint=None: predicted_values(
            predictor, params, assess_obs, assess_returns, query_obs, fingerprint
        )
    )
