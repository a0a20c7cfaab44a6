"""Brax adapter (`brax:halfcheetah`, `brax:reacher`, `brax:ant`; `brax:<name>@<backend>`).

The backend is part of the id: `brax:ant` runs on `spring`, the fastest of Brax's pipelines on a
CPU (about 2.3x `generalized`), and `brax:ant@generalized` or `@positional` name the others. One
spelling per environment, so env ids compare as strings: a bundle trained on one backend is refused
for a suite on another (returns are not comparable: the pipelines use different time steps).

Stored start states are the whole `pipeline_state` pytree plus the observation, flattened to dotted
`.npz` keys (`pipeline_state.x.pos`, ...). A restart from (q, qd) alone is not exact on `spring`
(Ant's x is off by 4e-2 and rewards differ from the first step); the whole pytree is, bit for bit
(1-3 KB per state). The field names differ between backends, so stored states of one backend do
not load into another.

Brax environments never reset themselves unless wrapped; this adapter keeps its own clock so the
suite's horizon truncates an episode, and clips actions to [-1, 1], the actuators' control range
(PureJaxRL's `ClipAction`): a Gaussian policy's samples are unbounded, and Brax's control cost
would otherwise charge for the part of an action the actuator ignores.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass, replace
from functools import cache, cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from evagate.envs.base import ActionSpace, EnvStep
from evagate.envs.ids import BRAX_BACKENDS
from evagate.envs.mujoco_log import route_mujoco_warnings
from evagate.envs.static import check_state_fields
from evagate.errors import EnvironmentSpecError

BRAX_NAMES = {"halfcheetah": "halfcheetah", "reacher": "reacher", "ant": "ant"}
DEFAULT_EPISODE_LENGTH = 1000  # Brax's training default and the paper's general trajectory length (D.2)
INSTALL_HINT = "pip install 'evagate[brax]'"


def split_brax_id(env_id: str) -> tuple[str, str]:
    """`brax:ant@generalized` -> ("ant", "generalized"); `brax:ant` -> ("ant", "spring")."""
    name, _, backend = env_id.partition(":")[2].partition("@")
    return name, backend or BRAX_BACKENDS[0]


@contextlib.contextmanager
def _quiet():
    """Brax on import and load: mujoco's MJX prints a line about `warp` to stdout, which would
    corrupt `--json -`, and Brax warns that it is no longer maintained."""
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def import_brax_envs():
    """`brax.envs`, imported quietly, or a one-line error saying how to install it."""
    try:
        with _quiet():
            from brax import envs
    except ImportError as exc:
        raise EnvironmentSpecError(
            f"brax environments need the [brax] extra ({exc}); install it with: {INSTALL_HINT}", field="env"
        ) from None
    return envs


@cache
def _brax_environment(env_id: str) -> tuple[Any, int]:
    """One Brax environment per id in a process, and its observation size. Brax's
    `observation_size` runs a reset op by op: 7-8 s in a fresh process on CPU, where each op
    compiles, and 0.2-0.8 s more for each further environment object, so it is done once per id,
    not for every adapter. Tracing the reset abstractly for the size takes 0.3-0.4 s, but a Brax
    suite's whole build took as long that way (10.2-11.0 s either way, paired), and under jax
    0.10.2 it once made the suite's ahead-of-time compiled rollouts expect more arguments than they
    were given, so the eager reset stays, before anything traces the environment."""
    name, backend = split_brax_id(env_id)
    envs = import_brax_envs()
    route_mujoco_warnings()  # Brax compiles its model with MuJoCo, whose warnings would go to a file
    with _quiet():
        env = envs.get_environment(BRAX_NAMES[name], backend=backend)
        return env, int(env.observation_size)


@struct.dataclass
class BraxParams:
    # A pytree leaf, as in gymnax's params: one compiled step serves every horizon.
    max_steps_in_episode: Any = DEFAULT_EPISODE_LENGTH


@struct.dataclass
class BraxState:
    pipeline_state: Any
    obs: jax.Array
    time: jax.Array  # [] int32: steps since the episode (or the assessment) started


@dataclass(frozen=True)
class BraxEnv:
    env_id: str

    @property
    def _env(self):
        return _brax_environment(self.env_id)[0]

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return (_brax_environment(self.env_id)[1],)

    @cached_property
    def action_space(self) -> ActionSpace:
        return ActionSpace(kind="continuous", shape=(int(self._env.action_size),))

    def default_params(self) -> BraxParams:
        return BraxParams()

    def with_time_limit(self, params: BraxParams, horizon: int) -> BraxParams:
        return replace(params, max_steps_in_episode=jnp.int32(horizon))

    def reset(self, key: jax.Array, params: BraxParams) -> tuple[jax.Array, BraxState]:
        state = self._env.reset(key)
        return state.obs, BraxState(state.pipeline_state, state.obs, jnp.int32(0))

    def reset_to(self, stored_state: BraxState, params: BraxParams) -> tuple[jax.Array, BraxState]:
        state = replace(stored_state, time=jnp.zeros_like(stored_state.time))
        return state.obs, state

    def step(self, key: jax.Array, state: BraxState, action: jax.Array, params: BraxParams) -> EnvStep:
        from brax.envs.base import State

        zero = jnp.zeros((), jnp.float32)
        # A fresh dict: Brax's step updates the metrics dict in place.
        brax_state = State(state.pipeline_state, state.obs, zero, zero, dict(self._metrics_template))
        out = self._env.step(brax_state, jnp.clip(action, -1.0, 1.0))
        time = state.time + 1
        terminated = out.done > 0.5
        truncated = time >= params.max_steps_in_episode
        return EnvStep(
            out.obs, BraxState(out.pipeline_state, out.obs, time), out.reward.astype(jnp.float32), terminated, truncated
        )

    @cached_property
    def _metrics_template(self) -> dict[str, jax.Array]:
        shapes = jax.eval_shape(self._env.reset, jax.random.PRNGKey(0)).metrics
        return {name: jnp.zeros(s.shape, s.dtype) for name, s in shapes.items()}

    @cached_property
    def _template_state(self) -> BraxState:
        """A `BraxState` of `ShapeDtypeStruct`s: the shapes and dtypes a jitted reset gives."""
        return jax.eval_shape(lambda key: self.reset(key, self.default_params())[1], jax.random.PRNGKey(0))

    @cached_property
    def _stored_structure(self) -> tuple[list[str], list[Any], Any]:
        """The stored part of a state (all but the clock): dotted leaf names, their shape structs,
        and the tree structure to rebuild it. `None` fields (spring's `contact`) are not leaves."""
        template = self._template_state
        leaves_with_paths, treedef = jax.tree_util.tree_flatten_with_path((template.pipeline_state, template.obs))
        names = ["obs" if path[0].idx == 1 else "pipeline_state." + _dotted(path[1:]) for path, _ in leaves_with_paths]
        return names, [leaf for _, leaf in leaves_with_paths], treedef

    def stored_states(self, arrays: dict[str, np.ndarray]) -> BraxState:
        names, specs, treedef = self._stored_structure
        k = check_state_fields(
            self.env_id, arrays, {name: tuple(spec.shape) for name, spec in zip(names, specs, strict=False)}
        )
        leaves = [
            jnp.asarray(np.asarray(arrays[name]), dtype=spec.dtype) for name, spec in zip(names, specs, strict=False)
        ]
        pipeline_state, obs = jax.tree_util.tree_unflatten(treedef, leaves)
        return BraxState(pipeline_state, obs, jnp.zeros((k,), jnp.int32))

    def state_arrays(self, states: BraxState) -> dict[str, np.ndarray]:
        names, _, _ = self._stored_structure
        leaves = jax.tree_util.tree_leaves((states.pipeline_state, states.obs))
        return {name: np.asarray(leaf) for name, leaf in zip(names, leaves, strict=False)}


def _dotted(path: tuple[Any, ...]) -> str:
    """A key path as `x.pos` (attribute names, dict keys and sequence indices joined by dots)."""
    parts = [getattr(entry, "name", getattr(entry, "key", getattr(entry, "idx", None))) for entry in path]
    return ".".join(str(part) for part in parts)
