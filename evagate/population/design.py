"""Assessment design (`evagate suite design`): which start states, assessment horizon H_A and
rollouts per state M make a suite's assessment tell a population of policies apart, for a budget
of environment steps per assessment (k x M x H_A).

The paper draws its start states at random from a base policy's rollouts and names that as a
limitation. Here a pool of candidate states is drawn from the deployment start distribution mu_D
(a share `deployment_share` of it, 0 by default), and, for the rest, from the rollouts of the zoo's
best fit policy and of the uniform policy; for each (H_A, M) every fit member of the zoo is assessed
from every pool state twice, on two independent draws; then, per budget, states are added greedily
while they lower the cross-validated error over the fit members' groups of the predictor the gate
will be fitted as (`predictor`: the neighbours predictor on returns and fingerprint statistics, or
ridge regression on the returns, `evagate fit --kind linear --no-fingerprint`;
`evagate.evaluation.fit`) on the first draw. A search over many states finds some whose noise
happens to track J on the draw it searched, so each design is scored, and the designs compared,
on the second draw: the error a fresh assessment will have, not the search's optimism. A budget's
design is the best of those that cost at most the budget.
Assessments from mu_D's own states over the deployment horizon are a small Monte Carlo evaluation,
which a linear predictor turns into J_hat; states from later in an episode say less about J when
good policies act alike there.
Only the zoo's fit split is used, so its calibration and test splits stay untouched by the design.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.envs.rollout import assessment_fn
from evagate.errors import InputError
from evagate.evaluation.fit import group_folds
from evagate.evaluation.measure import SuiteContext
from evagate.evaluation.rollouts import require_jittable
from evagate.evaluation.sample import sample_start_states
from evagate.nets.kinds import action_fingerprint
from evagate.nets.policy import shared_kernel_form, uniform_policy_for
from evagate.nets.predictor import fingerprint_summary
from evagate.population.manifest import check_zoo_fits, member_bundle, read_manifest


@dataclass(frozen=True)
class Design:
    horizon: int
    rollouts: int
    gamma: float  # the assessment's discount
    states: tuple[int, ...]  # indices into the pool
    cv_rmse: float  # on the second draw of returns, which the search did not see
    search_rmse: float = float("nan")  # on the draw the states were chosen on (optimistic)

    @property
    def steps(self) -> int:
        return len(self.states) * self.rollouts * self.horizon


@dataclass
class DesignResult:
    pool_states: Any  # batched env states [pool, ...]
    by_budget: dict[int, Design] = field(default_factory=dict)
    # (H_A, M, gamma) -> [(steps, rmse)]
    curves: dict[tuple[int, int, float], list[tuple[int, float]]] = field(default_factory=dict)
    baseline_rmse: float = float("nan")  # predicting every policy's J by the fit members' mean


DESIGN_PREDICTORS = ("neighbours", "linear")


def linear_cv_rmse(features: np.ndarray, values: np.ndarray, groups: list[str]) -> float:
    """The cross-validated RMSE of `evagate fit --kind linear`'s ridge regression over the groups."""
    from evagate.evaluation.fit import grouped_cv_ridge

    return float(np.sqrt(grouped_cv_ridge(features, values, groups)[1]))


def cv_rmse(features: np.ndarray, values: np.ndarray, labels: np.ndarray, neighbours: int = 3) -> float:
    from evagate.evaluation.fit import _neighbour_predictions

    errors = []
    for fold in np.unique(labels):
        train, test = labels != fold, labels == fold
        errors.extend(
            (_neighbour_predictions(features[train], values[train], features[test], neighbours) - values[test]) ** 2
        )
    return float(np.sqrt(np.mean(errors)))


def _features(returns: np.ndarray, summaries: np.ndarray | None, chosen: list[int]) -> np.ndarray:
    """returns `[P, pool]`, fingerprints `[P, pool, A]` -> `[P, d]` for the chosen pool states."""
    parts = [returns[:, chosen]]
    if summaries is not None:
        parts.append(np.stack([np.asarray(fingerprint_summary(jnp.asarray(s[chosen]))) for s in summaries]))
    return np.concatenate(parts, axis=1)


def greedy_states(
    returns: np.ndarray, fingerprints: np.ndarray | None, max_states: int, score: Callable[[np.ndarray], float]
) -> tuple[list[int], float]:
    """Forward selection of up to `max_states` pool states by `score` (a cross-validated RMSE) of
    the chosen states' features. -> (states, rmse)"""
    chosen: list[int] = []
    best: tuple[list[int], float] = ([], float("inf"))
    remaining = list(range(returns.shape[1]))
    while remaining and len(chosen) < max_states:
        scores = [(score(_features(returns, fingerprints, chosen + [i])), i) for i in remaining]
        rmse, pick = min(scores)
        chosen.append(pick)
        remaining.remove(pick)
        if rmse < best[1] - 1e-12:
            best = (list(chosen), rmse)
    return best


def select_and_check(
    returns: np.ndarray,
    check_returns: np.ndarray,
    fingerprints: np.ndarray | None,
    max_states: int,
    score: Callable[[np.ndarray], float],
) -> tuple[list[int], float, float]:
    """States chosen greedily by `score` on `returns` `[P, pool]`, then scored on `check_returns`,
    an independent draw of the same assessments. -> (states, search rmse, checked rmse)"""
    states, search_rmse = greedy_states(returns, fingerprints, max_states, score)
    return states, search_rmse, score(_features(check_returns, fingerprints, states))


def deployment_start_states(env: Any, params: Any, key: jax.Array, k: int) -> Any:
    """k states drawn from the environment's start distribution (its resets). -> `[k, ...]`"""
    return jax.vmap(lambda reset_key: env.reset(reset_key, params)[1])(jax.random.split(key, k))


def design(
    ctx: SuiteContext,
    folder: Path,
    budgets: tuple[int, ...],
    horizons: tuple[int, ...],
    rollouts: tuple[int, ...],
    pool: int = 24,
    max_states: int = 8,
    fingerprint: bool = True,
    seed: int = 0,
    progress: Callable[[str], None] = lambda message: None,
    deployment_share: float = 0.0,
    predictor: str = "neighbours",
    gammas: tuple[float, ...] = (),
) -> DesignResult:
    """`gammas`: the assessment discounts to try (default: the suite's own)."""
    require_jittable(ctx.assessment, "evagate suite design", str(ctx.loaded.path), "assessment.env")
    if predictor not in DESIGN_PREDICTORS:
        raise InputError(f"must be one of {', '.join(DESIGN_PREDICTORS)}, not '{predictor}'", field="--predictor")
    if not 0.0 <= deployment_share <= 1.0:
        raise InputError(f"must be in [0, 1], not {deployment_share}", field="--deployment-share")
    gammas = tuple(dict.fromkeys(gammas)) or (ctx.loaded.suite.assessment.gamma,)  # each discount once, in order
    if not all(0.0 < g <= 1.0 for g in gammas):
        raise InputError(f"must each be in (0, 1], not {list(gammas)}", field="--gammas")
    if not any(budget >= horizon * m for budget in budgets for horizon in horizons for m in rollouts):
        raise InputError(
            f"no design fits budgets {list(budgets)}: one state of H_A {min(horizons)} with M "
            f"{min(rollouts)} costs {min(horizons) * min(rollouts)} steps",
            field="--budgets",
        )
    manifest = read_manifest(folder)
    check_zoo_fits(manifest, ctx, folder)
    names = manifest.names("fit")
    if len(names) < 6:
        raise InputError(f"has {len(names)} fit members; a design needs at least 6", file=str(folder), field="members")
    members = [manifest.members[name] for name in names]
    labels = group_folds([m.group for m in members])
    values = np.asarray([m.value for m in members])
    bundles = [member_bundle(Path(folder), manifest, name) for name in names]
    env, params = ctx.assessment, ctx.assessment.default_params()
    pool_key, assess_key = jax.random.split(jax.random.PRNGKey(seed))
    best = bundles[int(np.argmax(values))]
    assert best.policy is not None  # a zoo's members are policy bundles
    uniform = uniform_policy_for(env.action_space)
    from_start = int(round(pool * deployment_share))
    visited = pool - from_start
    parts = [
        sample_start_states(
            env, best.policy, best.policy_params, jax.random.fold_in(pool_key, 0), visited - visited // 2, 16, 100
        )
        if visited - visited // 2
        else None,
        sample_start_states(env, uniform, {}, jax.random.fold_in(pool_key, 1), visited // 2, 16, 100)
        if visited // 2
        else None,
        deployment_start_states(env, params, jax.random.fold_in(pool_key, 2), from_start) if from_start else None,
    ]
    pool_states = jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves), *[s for s in parts if s is not None])
    pool_obs = jax.vmap(lambda s: env.reset_to(s, params)[0])(pool_states)
    fingerprints = None
    if fingerprint and predictor == "neighbours":  # the linear design is of the returns-only linear gate
        prints = [
            action_fingerprint(b.policy, jax.tree_util.tree_map(jnp.asarray, b.policy_params), pool_obs)
            for b in bundles
        ]
        if all(p is not None for p in prints) and ctx.deployment.action_space.kind == "discrete":
            fingerprints = np.stack([np.asarray(p) for p in prints])
    result = DesignResult(
        pool_states=pool_states, baseline_rmse=cv_rmse(np.zeros((len(values), 1)), values, labels, len(values))
    )
    groups = [m.group for m in members]
    score: Callable[[np.ndarray], float] = (
        (lambda features: linear_cv_rmse(features, values, groups))
        if predictor == "linear"
        else (lambda features: cv_rmse(features, values, labels))
    )
    kernel_forms = [shared_kernel_form(b.policy, b.policy_params) for b in bundles]
    check_key = jax.random.fold_in(assess_key, len(kernel_forms))  # apart from every member's first-draw key

    def measure(horizon: int, m: int, gamma: float, key: jax.Array) -> np.ndarray:
        return np.stack(
            [
                np.asarray(
                    assessment_fn(env, policy, horizon, gamma, m)(
                        policy_params, params, pool_states, jax.random.fold_in(key, i)
                    )[1]
                ).mean(axis=1)
                for i, (policy, policy_params) in enumerate(kernel_forms)
            ]
        )  # [P, pool]

    for gamma in gammas:
        for horizon in horizons:
            for m in rollouts:
                if horizon * m > max(budgets):  # not one state of it fits any budget
                    continue
                returns = measure(horizon, m, gamma, assess_key)
                check_returns = measure(horizon, m, gamma, check_key)
                curve = []
                for budget in budgets:
                    cap = min(max_states, budget // (horizon * m))
                    if cap < 1:
                        continue
                    states, search_rmse, rmse = select_and_check(returns, check_returns, fingerprints, cap, score)
                    candidate = Design(horizon, m, gamma, tuple(states), rmse, search_rmse)
                    curve.append((candidate.steps, rmse))
                    current = result.by_budget.get(budget)
                    if current is None or rmse < current.cv_rmse - 1e-12:
                        result.by_budget[budget] = candidate
                result.curves[(horizon, m, gamma)] = curve
                progress(
                    f"H_A {horizon}, M {m}, gamma {gamma:g}: cross-validated RMSE on the second draw "
                    + ", ".join(f"{rmse:.3g} at {steps} steps" for steps, rmse in curve)
                )
    cheapest_best: Design | None = None
    for budget in sorted(result.by_budget):  # a budget allows every cheaper design too
        if cheapest_best is not None and cheapest_best.cv_rmse <= result.by_budget[budget].cv_rmse:
            result.by_budget[budget] = cheapest_best
        cheapest_best = result.by_budget[budget]
    return result
