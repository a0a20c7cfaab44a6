"""The adapter protocol every environment family implements (gymnax-style, functional).

An adapter object holds no episode state: state and params are pytrees passed explicitly, so
every function can be jitted and vmapped. `step` never resets automatically: fixed-horizon
assessment rollouts must not be contaminated by a new episode, so the rollout masks rewards
after the first `terminated | truncated` instead (and training, which wants resets, asks for
them explicitly with `reset`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

if TYPE_CHECKING:  # annotations only: `suite validate` imports this module without starting JAX
    import jax


@dataclass(frozen=True)
class ActionSpace:
    """`discrete` with `n` actions, or `continuous` with a `shape` (bounds live in the env)."""

    kind: str
    n: int | None = None
    shape: tuple[int, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "n": self.n, "shape": list(self.shape)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ActionSpace:
        return cls(kind=data["kind"], n=data.get("n"), shape=tuple(data.get("shape", ())))


class EnvStep(NamedTuple):
    """One transition, as gymnax 1.0's `step` gives it but without the automatic reset."""

    obs: jax.Array
    state: Any
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array


class StoredStateError(ValueError):
    """A stored start state does not fit the environment (the caller adds file and field)."""


class EnvAdapter(Protocol):
    @property
    def env_id(self) -> str: ...

    @property
    def observation_shape(self) -> tuple[int, ...]: ...

    @property
    def action_space(self) -> ActionSpace: ...

    def __hash__(self) -> int: ...  # compiled rollouts are cached per environment

    def default_params(self) -> Any:
        """The environment's parameters pytree."""

    def with_time_limit(self, params: Any, horizon: int) -> Any:
        """Params whose episodes are truncated after `horizon` steps (training's episode length)."""

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]:
        """Draw s ~ mu (the environment's own start distribution): (obs, state)."""

    def reset_to(self, stored_state: Any, params: Any) -> tuple[jax.Array, Any]:
        """Start from one stored state (unbatched): (obs, state), with the clock at 0."""

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> EnvStep:
        """One transition, never resetting."""

    def stored_states(self, arrays: dict[str, np.ndarray]) -> Any:
        """Turn a suite's start-state arrays (leading axis k) into a batched state pytree.

        Raises `StoredStateError` when the arrays do not fit this environment."""

    def state_arrays(self, states: Any) -> dict[str, np.ndarray]:
        """The inverse of `stored_states`: a batched state pytree `[k, ...]` as `.npz` arrays."""
