"""A user-defined evagate policy kind: a small convolutional policy for MinAtar, written in flax.

A package provides a kind by declaring its class in the `evagate.policy_kinds` entry-point group
under the name `DISTRIBUTION/NAME` (see `demo_cnn_policy-0.1.dist-info/entry_points.txt`, as
`pip install` would write it from `[project.entry-points."evagate.policy_kinds"]`). The class is a
frozen dataclass of its config, with `kind`, `config()`, `init(key)`, `action(params, obs, key)`
and, for the gate's action fingerprint, `action_probs(params, obs)`. A bundle stores the kind's
name, this config and the arrays: never this code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


class ConvNet(nn.Module):
    actions: int
    channels: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.relu(nn.Conv(self.channels, (3, 3))(obs.astype(jnp.float32)[None]))  # [1, H, W, C]
        x = nn.relu(nn.Dense(64)(x.reshape(-1)))
        return nn.Dense(self.actions)(x)


@dataclass(frozen=True)
class MinAtarCNN:
    observation_shape: tuple[int, ...]
    num_actions: int
    channels: int = 8
    kind: str = "demo-cnn-policy/minatar-cnn"

    def __post_init__(self):
        object.__setattr__(self, "observation_shape", tuple(self.observation_shape))

    @property
    def network(self) -> ConvNet:
        return ConvNet(self.num_actions, self.channels)

    def config(self) -> dict[str, Any]:
        return {
            "observation_shape": list(self.observation_shape),
            "num_actions": self.num_actions,
            "channels": self.channels,
        }

    def init(self, key: jax.Array) -> dict[str, Any]:
        return self.network.init(key, jnp.zeros(self.observation_shape))

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return jax.nn.softmax(self.network.apply(params, obs))

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.categorical(key, self.network.apply(params, obs))
