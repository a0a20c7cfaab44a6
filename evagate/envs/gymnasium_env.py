"""gymnasium adapter (`gymnasium:<id>`): the environments users already have, run host-side.

gymnasium environments are Python objects with their own state, so nothing here is jitted: the
rollouts in `evagate.envs.host_rollout` step a pool of environments in a Python loop and batch only the
policy's forward pass (jitted) over the pool. The adapter is *host-side* (`host_side = True`):
code that needs a jittable environment (training, OPE logging) refuses it with a clear error.

Starting an assessment from a stored state needs an environment-specific **state hook**, because
gymnasium has no general "set state". A hook says which arrays make up a state (`fields`), reads
them from a live environment (`capture`), and restores them right after `env.reset()` (`restore`),
so the time limit counts from the restart. Shipped hooks: CartPole-v1 and Pendulum-v1 (their
`unwrapped.state`) and the MuJoCo family (the full integration state; `set_state(qpos, qvel)`
alone leaves Ant's contact-force observations off by 1.0). Users add hooks for their own
environments with `register_state_hook` or, for the CLI, an installed entry point in the group
`evagate.state_hooks` (evagate's docs/gymnasium.md).
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol, TypeGuard

import numpy as np

from evagate.envs.base import ActionSpace, StoredStateError
from evagate.envs.mujoco_log import route_mujoco_warnings
from evagate.envs.static import check_state_fields
from evagate.errors import EnvironmentSpecError

HOOK_ENTRY_POINTS = "evagate.state_hooks"


class StateHook(Protocol):
    """How to store and restore one environment's state (all arrays are numpy, one state each)."""

    def fields(self, env: Any) -> dict[str, tuple[int, ...]]:
        """Name -> shape of each array that makes up one stored state."""

    def capture(self, env: Any) -> dict[str, np.ndarray]:
        """The live environment's state, as those arrays."""

    def restore(self, env: Any, state: dict[str, np.ndarray]) -> np.ndarray:
        """Put `state` into `env` (just reset) and return the observation there."""


@dataclass(frozen=True)
class UnwrappedStateHook:
    """Environments whose whole state is the vector `env.unwrapped.state` (classic control).
    `observe` turns the unwrapped environment into its observation after the state is set."""

    size: int
    observe: Callable[[Any], np.ndarray]

    def fields(self, env: Any) -> dict[str, tuple[int, ...]]:
        return {"state": (self.size,)}

    def capture(self, env: Any) -> dict[str, np.ndarray]:
        return {"state": np.array(env.unwrapped.state, dtype=np.float64)}

    def restore(self, env: Any, state: dict[str, np.ndarray]) -> np.ndarray:
        env.unwrapped.state = np.array(state["state"], dtype=np.float64)
        return self.observe(env.unwrapped)


class MujocoStateHook:
    """MuJoCo environments (gymnasium's `MujocoEnv`): the full integration state from
    `mj_getState`, restored with `mj_setState`, then `mj_forward` and `mj_rnePostConstraint` so
    every derived quantity belongs to the restored state (`set_state(qpos, qvel)` alone leaves the
    contact forces `cfrc_ext` stale).

    That is not yet the environment as a step left it: `mj_step` computes positions and forces
    *before* it integrates, so after a step `xpos`, `cfrc_ext` and the other derived arrays lag one
    sub-step behind `qpos`, and gymnasium reads them (Ant's first reward after a fresh `mj_forward`
    was off by 1.6e-4: its velocity is a difference of `xpos`). The hook therefore also stores those
    derived arrays and writes them back last, so a restart reproduces the trajectory bit for bit."""

    DERIVED = (
        "xpos",
        "xquat",
        "xipos",
        "ximat",
        "cinert",
        "cvel",
        "cfrc_ext",
        "cfrc_int",
        "qfrc_actuator",
        "sensordata",
    )

    @staticmethod
    def _spec():
        import mujoco

        return mujoco.mjtState.mjSTATE_INTEGRATION

    def fields(self, env: Any) -> dict[str, tuple[int, ...]]:
        import mujoco

        u = env.unwrapped
        return {
            "integration_state": (int(mujoco.mj_stateSize(u.model, self._spec())),),
            "derived": (sum(getattr(u.data, name).size for name in self.DERIVED),),
        }

    def capture(self, env: Any) -> dict[str, np.ndarray]:
        import mujoco

        u = env.unwrapped
        out = np.empty(mujoco.mj_stateSize(u.model, self._spec()), dtype=np.float64)
        mujoco.mj_getState(u.model, u.data, out, self._spec())
        derived = np.concatenate([getattr(u.data, name).ravel() for name in self.DERIVED]).astype(np.float64)
        return {"integration_state": out, "derived": derived}

    def restore(self, env: Any, state: dict[str, np.ndarray]) -> np.ndarray:
        import mujoco

        u = env.unwrapped
        mujoco.mj_setState(u.model, u.data, np.asarray(state["integration_state"], dtype=np.float64), self._spec())
        mujoco.mj_forward(u.model, u.data)
        mujoco.mj_rnePostConstraint(u.model, u.data)
        offset, derived = 0, np.asarray(state["derived"], dtype=np.float64)
        for name in self.DERIVED:
            target = getattr(u.data, name)
            target[...] = derived[offset : offset + target.size].reshape(target.shape)
            offset += target.size
        return u._get_obs()


def _cartpole_obs(unwrapped: Any) -> np.ndarray:
    return np.array(unwrapped.state, dtype=np.float32)  # CartPole's observation is its state


BUILTIN_HOOKS: dict[str, StateHook] = {
    "CartPole-v1": UnwrappedStateHook(4, _cartpole_obs),
    "Pendulum-v1": UnwrappedStateHook(2, lambda u: u._get_obs()),
}
_MUJOCO = MujocoStateHook()
_registered: dict[str, StateHook] = {}


def register_state_hook(name: str, hook: StateHook) -> None:
    """Use `hook` for `gymnasium:<name>` in this process (it replaces a shipped one)."""
    _registered[name] = hook


def _entry_point_hook(name: str) -> StateHook | None:
    """A hook an installed package declares for `name` (group `evagate.state_hooks`). Its module
    is imported before `gymnasium.make`, so it may also register the environment itself."""
    for entry in importlib.metadata.entry_points(group=HOOK_ENTRY_POINTS):
        if entry.name == name:
            try:
                loaded = entry.load()
                return loaded() if isinstance(loaded, type) else loaded
            except Exception as exc:  # the plugin's own code failed on import
                raise EnvironmentSpecError(
                    f"the {HOOK_ENTRY_POINTS} entry point '{entry.value}' failed to load: {type(exc).__name__}: {exc}",
                    field=f"gymnasium:{name}",
                ) from None
    return None


def find_state_hook(name: str, env: Any) -> StateHook | None:
    """The hook for `gymnasium:<name>` registered in-process, shipped, or MuJoCo's (an installed
    plugin's comes first: `GymnasiumEnv.hook`)."""
    made = getattr(getattr(env, "spec", None), "id", None)  # `CartPole` is made as its newest, CartPole-v1
    for candidate in dict.fromkeys(n for n in (name, made) if n):
        if candidate in _registered:
            return _registered[candidate]
        if candidate in BUILTIN_HOOKS:
            return BUILTIN_HOOKS[candidate]
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # the mujoco extra is not installed
        return None
    return _MUJOCO if isinstance(env.unwrapped, MujocoEnv) else None


@dataclass(frozen=True)
class GymnasiumEnv:
    """`gymnasium:<id>`, host-side. Batched start states are a dict of arrays `[k, ...]`, one per
    field of the environment's state hook."""

    env_id: str
    host_side = True

    @property
    def name(self) -> str:
        return self.env_id.partition(":")[2]

    @cached_property
    def _entry_hook(self) -> StateHook | None:
        return None if self.name in _registered else _entry_point_hook(self.name)

    def make(self) -> Any:
        """A new environment instance (its own state and random generator)."""
        import gymnasium

        self._entry_hook  # noqa: B018 (an installed plugin may register the environment when imported)
        spec = gymnasium.envs.registry.get(self.name)
        if spec is not None and str(spec.entry_point).startswith("gymnasium.envs.mujoco"):
            route_mujoco_warnings()  # the model compiles in make: its warnings would go to a file
        try:
            return gymnasium.make(self.name, disable_env_checker=True)
        except gymnasium.error.Error as exc:
            raise EnvironmentSpecError(f"gymnasium cannot make '{self.name}': {exc}", field=self.env_id) from None
        except ImportError as exc:  # e.g. the MuJoCo family without the mujoco package
            raise EnvironmentSpecError(
                f"gymnasium's '{self.name}' needs a package that is not installed ({exc}); "
                "for MuJoCo: pip install 'evagate[mujoco]'",
                field=self.env_id,
            ) from None

    @cached_property
    def _probe(self) -> Any:
        return self.make()

    @cached_property
    def observation_shape(self) -> tuple[int, ...]:
        from gymnasium import spaces

        space = self._probe.observation_space
        if not isinstance(space, spaces.Box):  # a Tuple or Dict space has no shape a network reads
            raise EnvironmentSpecError(f"observation space {space} is not a Box (an array)", field=self.env_id)
        return tuple(int(n) for n in space.shape)

    @cached_property
    def action_space(self) -> ActionSpace:
        from gymnasium import spaces

        space = self._probe.action_space
        if isinstance(space, spaces.Discrete):
            return ActionSpace(kind="discrete", n=int(space.n))
        if isinstance(space, spaces.Box):
            return ActionSpace(kind="continuous", shape=tuple(int(n) for n in space.shape))
        raise EnvironmentSpecError(f"action space {space} is neither Discrete nor Box", field=self.env_id)

    def action_to_env(self, action: np.ndarray) -> Any:
        """One action of the policy, as the environment's `step` takes it."""
        if self.action_space.kind == "discrete":
            return int(action)
        return np.asarray(action, dtype=self._probe.action_space.dtype)

    @cached_property
    def hook(self) -> StateHook | None:
        return self._entry_hook or find_state_hook(self.name, self._probe)

    def require_hook(self) -> StateHook:
        if self.hook is None:
            raise StoredStateError(
                f"{self.env_id} has no state hook, so it cannot start from stored states: register one with "
                f"evagate.envs.gymnasium_env.register_state_hook or an '{HOOK_ENTRY_POINTS}' entry point "
                "(evagate's docs/gymnasium.md)"
            )
        return self.hook

    def stored_states(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        hook = self.require_hook()
        fields = hook.fields(self._probe)
        if set(arrays) == {"inline"} and len(fields) == 1:  # inline lists in the suite: the one field
            arrays = {next(iter(fields)): arrays["inline"]}
        check_state_fields(self.env_id, arrays, fields)
        for name in fields:
            if not np.all(np.isfinite(arrays[name])):
                raise StoredStateError(f"field '{name}' holds NaN or infinite values")
        return {name: np.asarray(arrays[name]) for name in fields}

    def state_arrays(self, states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {name: np.asarray(value) for name, value in states.items()}


def is_host_side(env: Any) -> TypeGuard[GymnasiumEnv]:
    return bool(getattr(env, "host_side", False))
