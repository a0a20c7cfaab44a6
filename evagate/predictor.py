"""Value predictors psi(s_D; Xi_A): a deployment value from the assessment behaviour.

Every kind answers `value(params, assess_obs [k, obs], assess_returns [k], query_obs [obs]) -> []`
and is rebuilt from `kind` + `config` (bundle metadata) alone.

- `linear` (Eq. 51): J_hat = b + sum_i w_i g(h_A^i). It ignores the query state, so it predicts a
  policy's value; `fit_linear` gives the minimum-norm least-squares weights (Eq. 53).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp


class Predictor(Protocol):
    kind: str

    def config(self) -> dict[str, Any]: ...

    def value(
        self,
        params: dict[str, jax.Array],
        assess_obs: jax.Array,
        assess_returns: jax.Array,
        query_obs: jax.Array,
    ) -> jax.Array: ...


@dataclass(frozen=True)
class LinearPredictor:
    """Eq. 51: V_hat = b + w . g(h_A), the same for every query state."""

    num_states: int
    intercept: bool = False
    kind: str = "linear"

    def config(self) -> dict[str, Any]:
        config = asdict(self)
        config.pop("kind")
        return config

    def value(self, params, assess_obs, assess_returns, query_obs) -> jax.Array:
        """assess_returns `[k]` -> scalar."""
        assert assess_returns.shape == (self.num_states,), assess_returns.shape
        return params["b"] + params["w"] @ assess_returns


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


PREDICTOR_KINDS = {"linear": LinearPredictor}


def predictor_from_config(kind: str, config: dict[str, Any]) -> Predictor:
    """Rebuild a predictor from its metadata. Raises KeyError / TypeError on an unknown kind or config."""
    return PREDICTOR_KINDS[kind](**config)


def predicted_values(predictor: Predictor, params, assess_obs, assess_returns, query_obs) -> jax.Array:
    """V_hat for each query state: query_obs `[N, obs]` -> `[N]` (J_hat is their mean)."""
    return jax.vmap(lambda q: predictor.value(params, assess_obs, assess_returns, q))(query_obs)
