"""Policy kinds as init/apply pairs in small frozen structs (Brax's habit).

Each kind is rebuilt from `kind` + `config` alone (the bundle's JSON metadata), so loading a
checkpoint never executes code it reads.

- `tabular`: a deterministic action table indexed by a gridworld observation
  `[grid_id, row, col]` (appendix G.1's five policies).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp


class Policy(Protocol):
    kind: str

    def config(self) -> dict[str, Any]:
        """JSON-serialisable configuration from which `policy_from_config` rebuilds it."""

    def init(self, key: jax.Array) -> dict[str, jax.Array]:
        """Fresh parameters."""

    def action(self, params: dict[str, jax.Array], obs: jax.Array, key: jax.Array) -> jax.Array:
        """An action for one observation `[obs]` (sampled for stochastic kinds)."""


@dataclass(frozen=True)
class TabularPolicy:
    """`table[grid_id, row, col]` is the action taken in that cell. Deterministic."""

    num_grids: int
    rows: int
    cols: int
    num_actions: int
    kind: str = "tabular"

    def config(self) -> dict[str, Any]:
        config = asdict(self)
        config.pop("kind")
        return config

    def init(self, key: jax.Array) -> dict[str, jax.Array]:
        table = jax.random.randint(key, (self.num_grids, self.rows, self.cols), 0, self.num_actions)
        return {"table": table.astype(jnp.int32)}

    def action(self, params: dict[str, jax.Array], obs: jax.Array, key: jax.Array) -> jax.Array:
        grid, row, col = (obs.astype(jnp.int32)[i] for i in range(3))
        return params["table"][grid, row, col]


POLICY_KINDS = {"tabular": TabularPolicy}


def policy_from_config(kind: str, config: dict[str, Any]) -> Policy:
    """Rebuild a policy from its metadata. Raises KeyError / TypeError on an unknown kind or config."""
    return POLICY_KINDS[kind](**config)

