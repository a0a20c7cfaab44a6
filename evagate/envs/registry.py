"""Builds adapters from env ids; heavy simulators are imported only when their id is used."""

from __future__ import annotations

from typing import cast

from evagate.envs.base import EnvAdapter
from evagate.envs.ids import env_id_problem
from evagate.errors import EnvironmentSpecError


def make_env(env_id: str) -> EnvAdapter:
    problem = env_id_problem(env_id)
    if problem:
        raise EnvironmentSpecError(problem, field="env")
    family = env_id.partition(":")[0]
    if family == "gridworld":
        from evagate.envs.gridworld import GRIDWORLDS

        return GRIDWORLDS[env_id]
    if family == "gymnax":
        from evagate.envs.gymnax_env import GymnaxEnv

        return GymnaxEnv(env_id)
    if family == "gymnasium":
        from evagate.envs.gymnasium_env import GymnasiumEnv

        env = GymnasiumEnv(env_id)
        env.observation_shape  # noqa: B018 (makes one instance now, so an unknown id fails here: exit 2)
        # Host-side: it has no functional reset/step, and callers roll it out through `evagate.evaluation.rollouts.rollouts_for`.
        return cast(EnvAdapter, env)
    if family == "brax":
        from evagate.envs.brax_env import BraxEnv, import_brax_envs

        import_brax_envs()  # without the [brax] extra: one line saying how to install it (exit 2)
        return BraxEnv(env_id)
    raise EnvironmentSpecError(f"the {family} adapter is not available in this version of evagate", field=env_id)
