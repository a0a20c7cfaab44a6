"""Builds adapters from env ids; heavy simulators are imported only when their id is used."""

from __future__ import annotations

from evagate.envs.base import EnvAdapter, StoredStateError
from evagate.envs.ids import env_id_problem
from evagate.errors import EnvironmentSpecError
from evagate.suite import LoadedSuite


def make_env(env_id: str) -> EnvAdapter:
    problem = env_id_problem(env_id)
    if problem:
        raise EnvironmentSpecError(problem, field="env")
    family = env_id.partition(":")[0]
    if family == "gridworld":
        from evagate.envs.gridworld import GRIDWORLDS

        return GRIDWORLDS[env_id]
    raise EnvironmentSpecError(f"the {family} adapter is not available in this version of evagate", field=env_id)


def suite_envs(loaded: LoadedSuite) -> tuple[EnvAdapter, EnvAdapter]:
    """(deployment, assessment) adapters of a suite, checked to share observation and action spaces."""
    suite = loaded.suite
    where = dict(file=str(loaded.path))
    try:
        deployment = make_env(suite.deployment.env)
    except EnvironmentSpecError as exc:
        raise EnvironmentSpecError(exc.message, field="deployment.env", **where) from None
    try:
        assessment = make_env(suite.assessment_env)
    except EnvironmentSpecError as exc:
        raise EnvironmentSpecError(exc.message, field="assessment.env", **where) from None
    # A policy for M_D must run in M_A (section 3): same observation and action spaces.
    if assessment.observation_shape != deployment.observation_shape:
        raise EnvironmentSpecError(
            f"observation shape {list(assessment.observation_shape)} differs from the deployment "
            f"environment's {list(deployment.observation_shape)}",
            field="assessment.env",
            **where,
        )
    if assessment.action_space != deployment.action_space:
        raise EnvironmentSpecError(
            "action space differs from the deployment environment's", field="assessment.env", **where
        )
    return deployment, assessment


def suite_start_states(loaded: LoadedSuite, assessment: EnvAdapter):
    """The suite's k assessment start states as the assessment adapter's batched state pytree."""
    try:
        return assessment.stored_states(loaded.start_states)
    except StoredStateError as exc:
        raise EnvironmentSpecError(str(exc), file=str(loaded.path), field="assessment.start_states") from None
