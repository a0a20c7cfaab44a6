"""gymnax MinAtar adapter (`gymnax:<Game>-MinAtar`).

gymnax 1.0's `env.step` returns six values and resets automatically; this adapter calls
`step_env` instead, so a fixed-horizon rollout never crosses into a new episode (the rollout masks
rewards after the first done). Stored start states are a flax state dict of the game's `EnvState`
with a leading axis of k states, written to `.npz` key by key (`flax.serialization.to_state_dict`);
they round-trip bit-exactly, and `time` is set to 0 at an assessment start so the time limit
counts from there.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from evagate.envs.base import ActionSpace, EnvStep
from evagate.envs.static import check_state_fields


@dataclass(frozen=True)
class GymnaxEnv:
    env_id: str

    @cached_property
    def _made(self):
        import gymnax

        return gymnax.make(self.env_id.partition(":")[2])

    @property
    def _env(self):
        return self._made[0]

    @cached_property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self._env.observation_space(self.default_params()).shape)

    @cached_property
    def action_space(self) -> ActionSpace:
        return ActionSpace(kind="discrete", n=int(self._env.num_actions))

    def default_params(self) -> Any:
        return self._made[1]

    def with_time_limit(self, params: Any, horizon: int) -> Any:
        return params.replace(max_steps_in_episode=horizon)

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]:
        return self._env.reset_env(key, params)

    def reset_to(self, stored_state: Any, params: Any) -> tuple[jax.Array, Any]:
        state = stored_state.replace(time=jnp.zeros_like(stored_state.time))
        return self._env.get_obs(state, params), state

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> EnvStep:
        obs, new_state, reward, terminated, _ = self._env.step_env(key, state, action, params)
        truncated = self._env.is_truncated(new_state, params)
        return EnvStep(obs, new_state, reward.astype(jnp.float32), terminated, truncated)

    @cached_property
    def _template_state(self) -> Any:
        """An `EnvState` of `ShapeDtypeStruct`s: the shapes and dtypes a jitted reset gives."""
        return jax.eval_shape(self._env.reset_env, jax.random.PRNGKey(0), self.default_params())[1]

    def stored_states(self, arrays: dict[str, np.ndarray]) -> Any:
        template = serialization.to_state_dict(self._template_state)
        check_state_fields(self.env_id, arrays, {name: tuple(spec.shape) for name, spec in template.items()})
        fields = {name: jnp.asarray(np.asarray(arrays[name]), dtype=spec.dtype) for name, spec in template.items()}
        return serialization.from_state_dict(self._template_state, fields)

    def state_arrays(self, states: Any) -> dict[str, np.ndarray]:
        return {name: np.asarray(value) for name, value in serialization.to_state_dict(states).items()}
