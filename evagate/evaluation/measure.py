"""What a suite measures of a policy: its assessment returns and its deployment returns.

`SuiteContext` builds a suite's environments and start states once; `check_*_fits` refuse a
bundle that was made for another environment or suite before any rollout runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from flax.errors import FlaxError

from evagate.bundle import Bundle
from evagate.envs.base import ActionSpace, EnvAdapter
from evagate.envs.registry import make_env
from evagate.envs.static import check_suite_environments, spaces_of
from evagate.errors import CheckpointError, EnvironmentSpecError, RuntimeFailure
from evagate.evaluation.rollouts import Rollouts, rollouts_for
from evagate.nets.kinds import action_fingerprint
from evagate.suite import LoadedSuite


@dataclass(frozen=True)
class SuiteContext:
    loaded: LoadedSuite
    deployment: EnvAdapter
    assessment: EnvAdapter
    start_states: Any  # batched assessment start states [k, ...]
    assessment_rollouts: Rollouts  # how each environment is rolled out, chosen once
    deployment_rollouts: Rollouts

    @classmethod
    def build(cls, loaded: LoadedSuite) -> SuiteContext:
        """Build the suite's adapters and start states, checking that they fit together."""
        deployment = _suite_env(loaded, loaded.suite.deployment.env, "deployment.env")
        assessment = _suite_env(loaded, loaded.suite.assessment_env, "assessment.env")
        start_states = check_suite_environments(
            str(loaded.path),
            spaces_of(deployment),
            spaces_of(assessment),
            assessment.stored_states,
            loaded.start_states,
        )
        path = str(loaded.path)
        return cls(
            loaded,
            deployment,
            assessment,
            start_states,
            rollouts_for(assessment, path, "assessment.env"),
            rollouts_for(deployment, path, "deployment.env"),
        )

    @property
    def k(self) -> int:
        return self.loaded.num_start_states


@dataclass(frozen=True)
class Behaviour:
    """A policy's assessment behaviour Xi_A: start observations `[k, obs]`, returns `[k, M]`."""

    start_obs: np.ndarray
    returns: np.ndarray
    compile_s: float

    @property
    def mean_returns(self) -> np.ndarray:
        """g(h_A^i) averaged over the M rollouts of each state (Eq. 31): `[k]`."""
        return self.returns.mean(axis=1)


@dataclass(frozen=True)
class DeploymentSample:
    """s_D ~ mu_D with their Monte Carlo returns g(h_D): `[N, obs]`, `[N]`."""

    query_obs: np.ndarray
    returns: np.ndarray
    compile_s: float

    @property
    def value(self) -> float:
        return float(self.returns.mean())

    @property
    def standard_error(self) -> float:
        n = len(self.returns)
        return float(self.returns.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")


def _suite_env(loaded: LoadedSuite, env_id: str, field: str) -> EnvAdapter:
    try:
        return make_env(env_id)
    except EnvironmentSpecError as exc:
        raise EnvironmentSpecError(exc.message, file=str(loaded.path), field=field) from None


def check_policy_fits(bundle: Bundle, ctx: SuiteContext) -> None:
    """Refuse a checkpoint without a policy, or made for another environment or observation shape.
    A policy trained in the suite's assessment environment fits too: trained and assessed in a
    simulator, deployed on the real system, is the sim-to-real case the gate exists for."""
    meta, suite = bundle.metadata, ctx.loaded.suite
    trained_for = meta.env.get("deployment")
    if bundle.policy is not None and trained_for not in (suite.deployment.env, suite.assessment_env):
        raise CheckpointError(
            f"trained for '{trained_for}', but suite {ctx.loaded.path} deploys to '{suite.deployment.env}'",
            file=str(bundle.path),
            field="metadata.env.deployment",
        )
    check_policy_runs_in(bundle, ctx.deployment)


def check_policy_runs_in(bundle: Bundle, env: EnvAdapter) -> None:
    """Refuse a checkpoint without a policy, or whose observations or actions are not `env`'s."""
    meta = bundle.metadata
    where = dict(file=str(bundle.path))
    if bundle.policy is None:
        raise CheckpointError("holds no policy (is it a predictor?)", **where, field="metadata.bundle_kind")
    if tuple(meta.observation_shape) != env.observation_shape:
        raise CheckpointError(
            f"observation shape {meta.observation_shape} differs from {env.env_id}'s {list(env.observation_shape)}",
            **where,
            field="metadata.observation_shape",
        )
    if meta.action_space != env.action_space.to_json():
        raise CheckpointError(f"action space differs from {env.env_id}'s", **where, field="metadata.action_space")
    check_policy_params(bundle, env.action_space)


# What a network's code raises, while it is traced, on parameters of another layout or shape.
LAYOUT_ERRORS = (KeyError, TypeError, ValueError, IndexError, AssertionError, AttributeError, FlaxError)


def check_policy_params(bundle: Bundle, action_space: ActionSpace | None = None) -> None:
    """The policy's parameters and config fit its kind, and its actions and action distribution
    fit `action_space`: abstract evaluations of an action and of the action fingerprint (no
    computation, whatever sizes the config claims)."""
    policy = bundle.policy
    assert policy is not None  # check_policy_runs_in refused a bundle without one
    where = dict(file=str(bundle.path), field="policy")
    obs_shape = tuple(bundle.metadata.observation_shape)
    obs = jax.ShapeDtypeStruct(obs_shape, np.float32)
    states = jax.ShapeDtypeStruct((2, *obs_shape), np.float32)  # a fingerprint over two start states
    try:
        action = jax.eval_shape(policy.action, bundle.policy_params, obs, jax.random.PRNGKey(0))
        fingerprint = jax.eval_shape(lambda p, o: action_fingerprint(policy, p, o), bundle.policy_params, states)
    except LAYOUT_ERRORS as exc:
        raise CheckpointError(
            f"its parameters or config do not fit policy kind '{policy.kind}' ({type(exc).__name__}: "
            f"{' '.join(str(exc).split())[:120]})",
            **where,
        ) from None
    except Exception as exc:
        if "/" not in policy.kind:  # a built-in kind that raises anything else is evagate's bug
            raise
        raise RuntimeFailure(
            f"plugin policy kind '{policy.kind}' raised {type(exc).__name__} while it was traced: "
            f"{' '.join(str(exc).split())[:120]}",
            file=str(bundle.path),
            field="metadata.policy.kind",
        ) from None
    for name, array in jax.tree_util.tree_leaves_with_path(bundle.policy_params):
        array = np.asarray(array)
        if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
            raise CheckpointError(
                "holds NaN or infinite values", file=str(bundle.path), field="policy" + jax.tree_util.keystr(name)
            )
    if action_space is None:
        return
    discrete = action_space.kind == "discrete"
    want_action = () if discrete else tuple(action_space.shape)
    got = (tuple(getattr(action, "shape", ())), np.dtype(getattr(action, "dtype", np.float32)))
    if got[0] != want_action or got[1].kind not in ("iu" if discrete else "f"):
        wanted = (
            f"an integer action (one of {action_space.n})"
            if discrete
            else f"a float action of shape {list(want_action)}"
        )
        raise CheckpointError(
            f"policy kind '{policy.kind}' acts with {got[1]} of shape {list(got[0])}, where the environment takes {wanted}",
            **where,
        )
    if discrete:
        # A kind whose parameters are actions (a table) can name one the environment does not have;
        # environments clip or wrap such an index silently, so it is refused here.
        problem = getattr(policy, "invalid_actions", lambda params, n: None)(bundle.policy_params, action_space.n)
        if problem:
            raise CheckpointError(f"{problem}, where the environment takes one of {action_space.n}", **where)
    if fingerprint is not None:
        width = action_space.n if discrete else 2 * math.prod(action_space.shape)
        if tuple(fingerprint.shape) != (2, width):
            per_state = list(fingerprint.shape[1:])
            raise CheckpointError(
                f"policy kind '{policy.kind}' gives an action distribution of shape {per_state} per state, where "
                f"the environment's actions need {width} ({'probabilities' if discrete else 'means and deviations'})",
                **where,
            )


def check_predictor_fits(bundle: Bundle, ctx: SuiteContext) -> None:
    """Refuse a bundle without a predictor, or one fitted on another suite's assessment protocol."""
    where = dict(file=str(bundle.path))
    if bundle.predictor is None:
        raise CheckpointError("holds no predictor (give one with --predictor)", **where, field="metadata.predictor")
    ref = bundle.metadata.suite
    if ref is None or ref.protocol_sha256 != ctx.loaded.protocol_sha256:
        fitted_for = f"suite '{ref.name}'" if ref else "no suite"
        raise CheckpointError(
            f"predictor was fitted for {fitted_for} with other deployment/assessment settings or start "
            f"states than {ctx.loaded.path} (if only the deployment environment differs, calibrate it for this suite "
            "with evagate calibrate --transfer-from FITTED_SUITE)",
            **where,
            field="metadata.suite.protocol_sha256",
        )
    num_states = getattr(bundle.predictor, "num_states", ctx.k)
    if num_states != ctx.k:
        raise CheckpointError(
            f"predictor reads {num_states} assessment returns; the suite has {ctx.k} start states",
            **where,
            field="metadata.predictor.config.num_states",
        )


def own_predictor(bundle: Bundle, ctx: SuiteContext) -> Bundle | None:
    """The bundle itself as its predictor where it holds one fitted for this suite, else None (a
    pair trained on a simulator's suite can still be verified on the real system's)."""
    if bundle.predictor is None:
        return None
    try:
        check_predictor_fits(bundle, ctx)
    except CheckpointError:
        return None
    return bundle


# Why a rollout's return is NaN (`evagate.nets.kinds.defined_action` makes it so for the policy).
UNDEFINED_RETURN = (
    "the policy's action distribution (or action) was NaN or infinite at a step it acted in, or the "
    "environment's rewards were"
)


def _finite(
    values: np.ndarray, what: str, bundle: Bundle, cause: str | None = None, each: str = "values"
) -> np.ndarray:
    """`values` if all are finite; else a runtime failure naming the bundle, how many of its `each`
    are not, and `cause`."""
    bad = int(np.sum(~np.isfinite(values)))
    if bad:
        counted = f"{what} are NaN or infinite in {bad} of {values.size} {each}"
        raise RuntimeFailure(f"{counted}: {cause}" if cause else counted, file=str(bundle.path))
    return values


def measure_behaviour(bundle: Bundle, ctx: SuiteContext, key: jax.Array) -> Behaviour:
    """The policy's assessment behaviour Xi_A from the suite's start states."""
    a = ctx.loaded.suite.assessment
    assert bundle.policy is not None  # the caller checked that the policy fits
    start_obs, returns, compile_s = ctx.assessment_rollouts.assessment(
        bundle.policy, bundle.policy_params, ctx.start_states, key, a.horizon, a.gamma, a.rollouts_per_state
    )
    return Behaviour(start_obs, _finite(returns, "assessment returns", bundle, UNDEFINED_RETURN, "rollouts"), compile_s)


def measure_deployment(bundle: Bundle, ctx: SuiteContext, key: jax.Array, episodes: int) -> DeploymentSample:
    """`episodes` s_D ~ mu_D with the policy's Monte Carlo returns from each."""
    d = ctx.loaded.suite.deployment
    assert bundle.policy is not None  # the caller checked that the policy fits
    query_obs, returns, compile_s = ctx.deployment_rollouts.deployment(
        bundle.policy, bundle.policy_params, key, d.horizon, d.gamma, episodes
    )
    return DeploymentSample(
        query_obs, _finite(returns, "deployment returns", bundle, UNDEFINED_RETURN, "rollouts"), compile_s
    )


def measure_deployment_repeats(
    bundle: Bundle, ctx: SuiteContext, key: jax.Array, states: int, repeats: int
) -> DeploymentSample:
    """`states` start states s_D ~ mu_D, each rolled out `repeats` times: returns `[S, R]`. An
    environment that cannot restart a state (host-side) rolls each out once (`[S, 1]`)."""
    d = ctx.loaded.suite.deployment
    if repeats <= 1:
        sample = measure_deployment(bundle, ctx, key, states)
        return DeploymentSample(sample.query_obs, sample.returns[:, None], sample.compile_s)
    assert bundle.policy is not None  # the caller checked that the policy fits
    query_obs, returns, compile_s = ctx.deployment_rollouts.deployment_repeats(
        bundle.policy, bundle.policy_params, key, d.horizon, d.gamma, states, repeats
    )
    return DeploymentSample(
        query_obs, _finite(returns, "deployment returns", bundle, UNDEFINED_RETURN, "rollouts"), compile_s
    )


def measure_fingerprint(bundle: Bundle, start_obs: np.ndarray) -> np.ndarray | None:
    """The policy's action distribution at the assessment start observations `[k, F]`, or None
    (`evagate.nets.kinds.action_fingerprint`). Zero environment steps."""
    params = jax.tree_util.tree_map(jax.numpy.asarray, bundle.policy_params)
    fingerprint = action_fingerprint(bundle.policy, params, jax.numpy.asarray(start_obs))
    if fingerprint is None:
        return None
    return _finite(
        np.asarray(fingerprint, dtype=np.float64), "the action distributions at the assessment start states", bundle
    )


def measure_queries(ctx: SuiteContext, key: jax.Array) -> tuple[np.ndarray, float]:
    """The suite's query states s_D ~ mu_D `[N, obs]` (J_hat is the mean prediction over them)."""
    return ctx.deployment_rollouts.query_states(key, ctx.loaded.suite.deployment.query_states)
