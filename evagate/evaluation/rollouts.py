"""How a suite's environments are rolled out: one seam, two implementations, chosen once per
environment (`rollouts_for`). `JittedRollouts` runs the jitted kernels of `evagate.envs.rollout`,
compiled ahead of time (the compile time is reported) and exported where exports are on, one per
base kind for a zoo's mixtures (`shared_kernel_form`);
`HostRollouts` runs the host-side loop of `evagate.envs.host_rollout` for gymnasium environments.
Callers never ask which one they hold."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import numpy as np

from evagate.envs import host_rollout
from evagate.envs.base import EnvAdapter
from evagate.envs.gymnasium_env import GymnasiumEnv, is_host_side
from evagate.envs.rollout import assessment_fn, deployment_fn, deployment_repeats_fn, query_states_fn
from evagate.errors import EnvironmentSpecError
from evagate.evaluation.sample import sample_start_states
from evagate.nets.policy import Policy, shared_kernel_form
from evagate.runtime.exported import exported_call

Returns = tuple[np.ndarray, np.ndarray, float]  # (start or query observations, returns, compile seconds)


class Rollouts(Protocol):
    """A policy in one environment: assessment and deployment returns, query and start states."""

    @property
    def env(self) -> EnvAdapter | GymnasiumEnv: ...

    @property
    def jittable(self) -> bool:
        """Whether training, logging and designs (which trace the environment) can use it."""

    def assessment(
        self, policy: Policy, params: Any, start_states: Any, key: jax.Array, horizon: int, gamma: float, rollouts: int
    ) -> Returns:
        """M rollouts from each of the k stored states -> (start obs `[k, obs]`, returns `[k, M]`, compile_s)."""

    def deployment(
        self, policy: Policy, params: Any, key: jax.Array, horizon: int, gamma: float, episodes: int
    ) -> Returns:
        """s_D ~ mu_D and their returns -> (`[N, obs]`, `[N]`, compile_s)."""

    def deployment_repeats(
        self, policy: Policy, params: Any, key: jax.Array, horizon: int, gamma: float, states: int, repeats: int
    ) -> Returns:
        """`states` s_D ~ mu_D, each rolled out `repeats` times -> (`[S, obs]`, `[S, R]`, compile_s); a
        host-side environment cannot restart a sampled state, so there R is 1."""

    def query_states(self, key: jax.Array, count: int) -> tuple[np.ndarray, float]:
        """s_D ~ mu_D without a rollout -> (`[N, obs]`, compile_s)."""

    def sample_states(self, policy: Policy, params: Any, key: jax.Array, k: int, episodes: int, steps: int) -> Any:
        """k states drawn among the live steps of `episodes` rollouts of the policy -> `[k, ...]`."""


def rollouts_for(env: EnvAdapter, file: str | None = None, field: str | None = None) -> Rollouts:
    """The rollouts of `env`; a host-side environment's failures name `file` and `field`."""
    if is_host_side(env):
        return HostRollouts(env, file, field)
    return JittedRollouts(env)


def require_jittable(env: EnvAdapter, what: str, file: str | None, field: str) -> None:
    """Refuse a host-side (gymnasium) environment where `what` needs a jittable one."""
    if not rollouts_for(env).jittable:
        raise EnvironmentSpecError(
            f"{what} needs a jittable environment (gymnax, brax, gridworld); {env.env_id} runs host-side, so it "
            "can deploy or assess a policy but not train or log one",
            file=file,
            field=field,
        )


def _timed_call(fn, *args, export_as: dict[str, Any] | None = None) -> tuple[Any, float]:
    """Compile ahead of time (timed apart from the run, for the report) and run once. With
    `export_as` (and exports on, see `evagate.runtime.exported`) a stored export replaces tracing;
    then the reported compile time is that of loading, compiling and running it."""
    start = time.perf_counter()
    if export_as is not None:
        call = exported_call(fn, args, export_as)
        if call is not None:
            out = jax.device_get(call())
            return out, time.perf_counter() - start
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - start
    return jax.device_get(compiled(*args)), compile_s


@dataclass(frozen=True)
class JittedRollouts:
    env: EnvAdapter
    jittable = True

    def assessment(self, policy, params, start_states, key, horizon, gamma, rollouts) -> Returns:
        policy, params = shared_kernel_form(policy, params)
        fn = assessment_fn(self.env, policy, horizon, gamma, rollouts)
        export = {
            "kernel": "assessment",
            "env": self.env.env_id,
            "policy": [policy.kind, policy.config()],
            "horizon": horizon,
            "gamma": gamma,
            "rollouts": rollouts,
        }
        (start_obs, returns), compile_s = _timed_call(
            fn, params, self.env.default_params(), start_states, key, export_as=export
        )
        return np.asarray(start_obs), np.asarray(returns), compile_s

    def deployment(self, policy, params, key, horizon, gamma, episodes) -> Returns:
        policy, params = shared_kernel_form(policy, params)
        fn = deployment_fn(self.env, policy, horizon, gamma, episodes)
        (query_obs, returns), compile_s = _timed_call(fn, params, self.env.default_params(), key)
        return np.asarray(query_obs), np.asarray(returns), compile_s

    def deployment_repeats(self, policy, params, key, horizon, gamma, states, repeats) -> Returns:
        policy, params = shared_kernel_form(policy, params)
        fn = deployment_repeats_fn(self.env, policy, horizon, gamma, states, repeats)
        (query_obs, returns), compile_s = _timed_call(fn, params, self.env.default_params(), key)
        return np.asarray(query_obs), np.asarray(returns), compile_s

    def query_states(self, key, count) -> tuple[np.ndarray, float]:
        fn = query_states_fn(self.env, count)
        export = {"kernel": "query-states", "env": self.env.env_id, "n": count}
        query_obs, compile_s = _timed_call(fn, self.env.default_params(), key, export_as=export)
        return np.asarray(query_obs), compile_s

    def sample_states(self, policy, params, key, k, episodes, steps) -> Any:
        policy, params = shared_kernel_form(policy, params)
        return sample_start_states(self.env, policy, params, key, k, episodes, steps)


@dataclass(frozen=True)
class HostRollouts:
    env: GymnasiumEnv
    file: str | None = None  # where a failure of the user's environment is reported
    field: str | None = None
    jittable = False

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except host_rollout.EnvironmentFailure as exc:
            raise host_rollout.EnvironmentFailure(exc.message, file=self.file, field=self.field) from None

    def assessment(self, policy, params, start_states, key, horizon, gamma, rollouts) -> Returns:
        return self._call(
            host_rollout.assessment_returns, self.env, policy, params, start_states, key, horizon, gamma, rollouts
        )

    def deployment(self, policy, params, key, horizon, gamma, episodes) -> Returns:
        return self._call(host_rollout.deployment_returns, self.env, policy, params, key, horizon, gamma, episodes)

    def deployment_repeats(self, policy, params, key, horizon, gamma, states, repeats) -> Returns:
        query_obs, returns, compile_s = self.deployment(policy, params, key, horizon, gamma, states)
        return query_obs, returns[:, None], compile_s

    def query_states(self, key, count) -> tuple[np.ndarray, float]:
        return self._call(host_rollout.query_states, self.env, key, count), 0.0

    def sample_states(self, policy, params, key, k, episodes, steps) -> Any:
        return self._call(host_rollout.sample_states, self.env, policy, params, key, k, episodes, steps)
