"""A reference population of policies (`evagate zoo`): what a gate's candidates look like.

A zoo is a folder `NAME.zoo/` built for one suite:
- `zoo.json`: the recipe, the suite it was measured on, and one record per member (its origin,
  group, split, bundle hash, Monte Carlo J and assessment returns);
- `policies/MEMBER.ckpt`: each member as an evagate policy bundle;
- `measurements/MEMBER.npz`: what `fit` and `calibrate` need of it: assessment start observations
  and returns, its action fingerprint, S deployment start states with R rollouts each, and an
  independent draw of query states (`evagate.evaluation.fit.policy_record`).

Members: snapshots of independent A2C training runs at equally spaced stages; perturbations of
their middle and final snapshots (logit temperature, parameter noise, epsilon-mixing with the
uniform policy, a favoured action); fresh random initialisations; the uniform policy. Every
member belongs to a group (its training run; a fresh initialisation or the uniform policy is a
group of its own), and groups are split, deterministically from the recipe's split seed, into
fit / calibration / test: a test candidate comes from a training run that neither fitted nor
calibrated the predictor.

Building is resumable: a member's bundle and measurement are written atomically as soon as they
exist, and the manifest after each member; a rerun skips what is there. Training runs checkpoint
their whole state after each stage (`training/`, removed once a batch of runs is done), so a rerun
continues a killed run where its last stage left it. One builder at a time
(a lock file).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle, load_bundle, make_metadata, save_bundle
from evagate.errors import InputError
from evagate.evaluation.fit import policy_record
from evagate.evaluation.measure import SuiteContext
from evagate.evaluation.rollouts import require_jittable
from evagate.nets.gaussian import GaussianMLPPolicy, MixedGaussianPolicy
from evagate.nets.kinds import noisy_params
from evagate.nets.policy import CategoricalMLPPolicy, MixedCategoricalPolicy, uniform_policy_for
from evagate.population.manifest import (
    MANIFEST,
    ZOO_FORMAT,
    ZooManifest,
    ZooMember,
    check_zoo_fits,
    file_sha256,
    member_bundle,
    member_record,
    read_manifest,
    save_measurement,
    write_manifest,
)
from evagate.runtime.atomic import exclusive_lock, remove_staging_leftovers

RUNS_PER_BATCH = 4


def check_split(split: tuple[float, ...]) -> None:
    """The fit / calibration / test fractions of a zoo's groups must be three non-negative numbers that sum to 1."""
    if len(split) != 3 or any(not np.isfinite(f) or f < 0 for f in split) or abs(sum(split) - 1.0) > 1e-6:
        raise InputError(
            f"must be three non-negative fractions (fit, calibration, test) that sum to 1, not {list(split)}",
            field="--split",
        )


@dataclass(frozen=True)
class ZooRecipe:
    """What a zoo holds. Seeds of training runs are the zoo's own (not those of shipped policies)."""

    seeds: tuple[int, ...] = tuple(range(7000, 7012))
    steps: int = 2_000_000  # per training run (A2C, beta 0; the learning rate anneals over this budget)
    stages: int = 4  # snapshots per run, equally spaced in updates (the last is the run's end)
    temperatures: tuple[float, ...] = (3.0,)  # logit temperature of perturbed copies
    noise: tuple[float, ...] = (0.5,)  # parameter noise, in units of each array's own standard deviation
    epsilons: tuple[float, ...] = (0.5,)  # mixed with the uniform policy
    favour: tuple[float, ...] = (0.5,)  # probability moved onto one action (the run's seed picks it)
    fresh: int = 12  # fresh random initialisations
    uniform: bool = True
    states: int = 512  # deployment start states per member
    rollouts_per_state: int = 2  # R: truth from states x R episodes, and de-biased squared errors
    split: tuple[float, ...] = (0.4, 0.25, 0.35)  # of groups: fit, calibration, test
    split_seed: int = 0

    def __post_init__(self) -> None:
        check_split(self.split)

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ZooRecipe:
        fields: dict[str, Any] = {
            key: tuple(value) if isinstance(value, list) else value for key, value in data.items()
        }
        return cls(**fields)


@dataclass(frozen=True)
class MemberSpec:
    name: str
    group: str
    origin: dict[str, Any] = field(default_factory=dict)


def member_specs(recipe: ZooRecipe) -> list[MemberSpec]:
    """Every member the recipe makes, in build order."""
    specs = []
    bases = sorted({recipe.stages // 2, recipe.stages}) if recipe.stages > 1 else [recipe.stages]
    for seed in recipe.seeds:
        group = f"run{seed}"
        for stage in range(1, recipe.stages + 1):
            stage_name = f"{group}-stage{stage}"
            specs.append(MemberSpec(stage_name, group, {"kind": "stage", "seed": seed, "stage": stage}))
            if stage not in bases:
                continue
            for t in recipe.temperatures:
                specs.append(
                    MemberSpec(
                        f"{stage_name}-temp{t:g}", group, {"kind": "temperature", "base": stage_name, "value": t}
                    )
                )
            for sigma in recipe.noise:
                specs.append(
                    MemberSpec(
                        f"{stage_name}-noise{sigma:g}", group, {"kind": "noise", "base": stage_name, "value": sigma}
                    )
                )
            for eps in recipe.epsilons:
                specs.append(
                    MemberSpec(f"{stage_name}-eps{eps:g}", group, {"kind": "epsilon", "base": stage_name, "value": eps})
                )
            for fav in recipe.favour:
                specs.append(
                    MemberSpec(
                        f"{stage_name}-favour{fav:g}", group, {"kind": "favour", "base": stage_name, "value": fav}
                    )
                )
    for i in range(recipe.fresh):
        specs.append(MemberSpec(f"fresh-{i}", f"fresh-{i}", {"kind": "fresh", "seed": 9_000_000 + i}))
    if recipe.uniform:
        specs.append(MemberSpec("uniform", "uniform", {"kind": "uniform"}))
    return specs


def group_splits(groups: list[str], recipe: ZooRecipe) -> dict[str, str]:
    """fit / calibration / test per group: a seeded shuffle of the sorted groups, cut at the
    recipe's fractions. With every fraction above 0, every split gets at least one group when there
    are three or more; a fraction of 0 gives its split none (a zoo of calibration runs only, say,
    to extend another zoo's calibration split with `evagate calibrate --append`)."""
    fractions = recipe.split
    ordered = sorted(set(groups))
    rng = np.random.default_rng(recipe.split_seed)
    order = [ordered[i] for i in rng.permutation(len(ordered))]
    n = len(order)
    if all(f > 0 for f in fractions):
        cut_fit = max(1, round(fractions[0] * n)) if n >= 3 else n
        cut_cal = min(n - 1, cut_fit + max(1, round(fractions[1] * n))) if n >= 3 else n
    else:
        cut_fit = 0 if fractions[0] == 0 else n if fractions[1] == fractions[2] == 0 else round(fractions[0] * n)
        cut_cal = cut_fit if fractions[1] == 0 else n if fractions[2] == 0 else cut_fit + round(fractions[1] * n)
    return {g: ("fit" if i < cut_fit else "calibration" if i < cut_cal else "test") for i, g in enumerate(order)}


# --- making members -------------------------------------------------------------------------


def _policy_bundle(
    path: Path, ctx: SuiteContext, policy: Any, params: dict[str, Any], origin: dict[str, Any], recipe: ZooRecipe
) -> Bundle:
    metadata = make_metadata(
        bundle_kind="policy",
        env={"deployment": ctx.deployment.env_id, "assessment": ctx.assessment.env_id},
        observation_shape=ctx.deployment.observation_shape,
        action_space=ctx.deployment.action_space,
        policy=policy,
        policy_params=params,
        training={"source": "evagate zoo", "origin": origin, "zoo_steps": recipe.steps},
    )
    return load_bundle(save_bundle(path, metadata, policy_params=params, overwrite=True))


def _actor_head(policy: CategoricalMLPPolicy) -> str:
    """flax names the MLP's Dense layers in creation order: actor and critic interleave, then the
    logits (Dense_{2 layers}) and the value head."""
    return f"Dense_{2 * policy.layers}"


def with_temperature(policy: Any, params: dict[str, Any], temperature: float) -> dict[str, Any]:
    """The same network made `temperature` times more random: its logits divided by it (the actor
    head scaled), or, for a Gaussian policy, its action standard deviation multiplied by it."""
    if isinstance(policy, GaussianMLPPolicy):
        network = dict(params["network"])
        inner = dict(network["params"])
        inner["log_std"] = np.asarray(inner["log_std"]) + np.float32(np.log(temperature))
        return {**params, "network": {**network, "params": inner}}
    head = _actor_head(policy)
    inner = dict(params["params"])
    inner[head] = {name: np.asarray(value) / temperature for name, value in inner[head].items()}
    return {**params, "params": inner}


def _stage_updates(recipe: ZooRecipe, num_updates: int) -> list[int]:
    return [max(1, round(num_updates * stage / recipe.stages)) for stage in range(1, recipe.stages + 1)]


def training_config(ctx: SuiteContext, recipe: ZooRecipe) -> Any:
    """The plain A2C (beta 0, no predictor) a zoo's training runs use: the suite's horizons and the
    recipe's steps. Refuses a recipe whose stages would not fall on distinct updates."""
    from evagate.train.driver import config_for_suite

    config = config_for_suite(ctx, total_timesteps=recipe.steps, beta=0.0, co_learn=False, track_predictor=False)
    if config.num_updates < recipe.stages:
        per_update = config.num_envs * config.num_steps
        raise InputError(
            f"{recipe.stages} stages need at least {recipe.stages} updates of {per_update:,} steps "
            f"(--steps {recipe.stages * per_update:,} or more); {recipe.steps:,} steps are "
            f"{config.num_updates} update{'s' if config.num_updates != 1 else ''}",
            field="--stages",
        )
    return config


def train_runs(
    ctx: SuiteContext,
    recipe: ZooRecipe,
    seeds: list[int],
    progress: Callable[[str], None],
    on_stage: Callable[[int, int, dict[str, Any]], None],
    checkpoint: Path | None = None,
) -> None:
    """Plain A2C (beta 0, no predictor) for `seeds`, vmapped together, handing each seed's policy
    parameters at each stage to `on_stage(seed, stage, params)`. With `checkpoint`, the whole
    training state is saved there after each stage and a rerun continues from it, bit-identically:
    a killed build loses at most one stage of training."""
    from evagate.train.driver import (
        CHECKPOINT,
        compile_then_release,
        initial_states,
        load_checkpoint,
        save_checkpoint,
    )
    from evagate.train.eva_a2c import make_train

    require_jittable(ctx.deployment, "evagate zoo", str(ctx.loaded.path), "deployment.env")
    # Plain A2C: the predictor is left out of the program, so none is given.
    config = training_config(ctx, recipe)
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    state = initial_states(fns, jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds)))
    identity = {"seeds": list(seeds), "recipe": recipe.to_json(), "protocol_sha256": ctx.loaded.protocol_sha256}
    done = 0
    if checkpoint is not None and (checkpoint / CHECKPOINT).exists():
        restored, saved = load_checkpoint(checkpoint, state)
        if saved.get("identity") == json.loads(json.dumps(identity)):
            state, done = restored, int(saved["updates"])
    update = jax.jit(jax.vmap(lambda s: fns.update(s)[0]), donate_argnums=0)  # in place, as `train` runs it
    compile_then_release(update.lower(state))  # as `train` does
    stages = _stage_updates(recipe, config.num_updates)
    while done < config.num_updates:
        state = update(state)
        done += 1
        if done in stages:
            params = jax.device_get(state.policy_params)
            for i, seed in enumerate(seeds):
                on_stage(seed, stages.index(done) + 1, jax.tree_util.tree_map(lambda x: np.asarray(x[i]), params))
            if checkpoint is not None and done < config.num_updates:
                save_checkpoint(checkpoint, state, {"identity": identity, "updates": done})
            progress(
                f"trained runs {seeds[0]}..{seeds[-1]}: stage {stages.index(done) + 1} of {len(stages)} "
                f"({done * config.num_envs * config.num_steps:,} steps)"
            )
    jax.block_until_ready(state)


# --- building ------------------------------------------------------------------------------


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(folder / ".lock", "built", str(folder)):
        for place in (folder, *(entry for entry in folder.iterdir() if entry.is_dir())):
            remove_staging_leftovers(place)  # what a killed build left half-written
        yield


def build_zoo(
    folder: Path,
    ctx: SuiteContext,
    recipe: ZooRecipe,
    seed: int = 0,
    progress: Callable[[str], None] = lambda message: None,
) -> ZooManifest:
    """Build (or resume building) the zoo in `folder` for the suite of `ctx`. -> the manifest."""
    folder = Path(folder)
    training_config(ctx, recipe)  # before the folder is made
    with _locked(folder):
        manifest_path = folder / MANIFEST
        loaded = ctx.loaded
        identity = {
            "suite": loaded.suite.name,
            "protocol_sha256": loaded.protocol_sha256,
            "recipe": recipe.to_json(),
            "remeasured_from": None,
        }
        if manifest_path.exists():
            manifest = read_manifest(folder)
            if manifest.identity() != identity:
                raise InputError(
                    "was built with another suite protocol or recipe; choose another folder",
                    file=str(manifest_path),
                    field="recipe",
                )
        else:
            manifest = ZooManifest.model_validate({"format": ZOO_FORMAT, **identity, "seed": seed, "members": {}})
        if manifest.seed != seed:
            raise InputError(f"was built with --seed {manifest.seed}", file=str(manifest_path), field="seed")
        specs = member_specs(recipe)
        splits = group_splits([spec.group for spec in specs], recipe)
        policies, measurements = folder / "policies", folder / "measurements"
        pending_runs = [
            s
            for s in recipe.seeds
            if not all((policies / f"run{s}-stage{j}.ckpt").exists() for j in range(1, recipe.stages + 1))
        ]
        base_policy = policy_of(ctx)

        def write_stage(run_seed: int, stage: int, params: dict[str, Any]) -> None:
            origin = {"kind": "stage", "seed": run_seed, "stage": stage}
            _policy_bundle(policies / f"run{run_seed}-stage{stage}.ckpt", ctx, base_policy, params, origin, recipe)

        # A few runs vmapped at a time: wider batches ran several times slower per step on 2 cores.
        for start in range(0, len(pending_runs), RUNS_PER_BATCH):
            batch = pending_runs[start : start + RUNS_PER_BATCH]
            training = folder / "training" / f"runs{batch[0]}-{batch[-1]}"
            train_runs(ctx, recipe, batch, progress, write_stage, training)
            shutil.rmtree(training, ignore_errors=True)  # every stage of the batch is a bundle now
        with contextlib.suppress(OSError):  # left where another batch's checkpoint is in it
            (folder / "training").rmdir()
        key = jax.random.PRNGKey(seed)
        for index, spec in enumerate(specs):
            if spec.name in manifest.members:
                continue
            path = policies / f"{spec.name}.ckpt"
            bundle = load_bundle(path) if path.exists() else _make_member(path, ctx, spec, recipe)
            record = policy_record(
                bundle, ctx, jax.random.fold_in(key, index), recipe.states, recipe.rollouts_per_state
            )
            measurement = measurements / f"{spec.name}.npz"
            save_measurement(measurement, record)
            manifest.members[spec.name] = ZooMember(
                group=spec.group,
                split=splits[spec.group],  # type: ignore[arg-type]  # group_splits gives one of SPLITS
                origin=spec.origin,
                bundle=f"policies/{spec.name}.ckpt",
                sha256=bundle.sha256,
                measurement=f"measurements/{spec.name}.npz",
                measurement_sha256=file_sha256(measurement),
                value=float(record.state_values.mean()),
                value_se=record.value_se,
                episodes=record.episodes,
                assessment_returns=[float(x) for x in record.assessment_returns],
            )
            write_manifest(folder, manifest)
            progress(
                f"measured {len(manifest.members)} of {len(specs)}: {spec.name} "
                f"J = {manifest.members[spec.name].value:.3f} ({splits[spec.group]})"
            )
        return manifest


def policy_of(ctx: SuiteContext) -> CategoricalMLPPolicy | GaussianMLPPolicy:
    from evagate.train.config import policy_for
    from evagate.train.driver import config_for_suite

    config = config_for_suite(ctx)
    return policy_for(ctx.deployment.action_space, ctx.deployment.observation_shape, config)


def _make_member(path: Path, ctx: SuiteContext, spec: MemberSpec, recipe: ZooRecipe) -> Bundle:
    origin = spec.origin
    kind = origin["kind"]
    if kind == "uniform":
        return _policy_bundle(path, ctx, uniform_policy_for(ctx.deployment.action_space), {}, origin, recipe)
    base_policy = policy_of(ctx)
    if kind == "fresh":
        params = jax.device_get(base_policy.init(jax.random.PRNGKey(origin["seed"])))
        return _policy_bundle(path, ctx, base_policy, params, origin, recipe)
    base = load_bundle(path.parent / f"{origin['base']}.ckpt")
    params = base.policy_params
    assert params is not None  # a zoo's members are policy bundles
    seed = int(hashlib.sha256(spec.name.encode()).hexdigest()[:8], 16)
    if kind == "temperature":
        return _policy_bundle(
            path, ctx, base_policy, with_temperature(base_policy, params, origin["value"]), origin, recipe
        )
    if kind == "noise":
        noisy = jax.device_get(
            noisy_params(jax.tree_util.tree_map(jnp.asarray, params), origin["value"], jax.random.PRNGKey(seed))
        )
        return _policy_bundle(path, ctx, base_policy, noisy, origin, recipe)
    config = base_policy.config()
    mixed: MixedGaussianPolicy | MixedCategoricalPolicy
    if isinstance(base_policy, GaussianMLPPolicy):
        if kind == "epsilon":
            mixed = MixedGaussianPolicy(**config, epsilon=origin["value"])
        else:  # favour: the mean pulled towards one corner of the control box, picked from the member's name
            corner = tuple(float(1 - 2 * ((seed >> bit) & 1)) for bit in range(base_policy.action_dim))
            mixed = MixedGaussianPolicy(**config, favoured_action=corner, favour=origin["value"])
        return _policy_bundle(path, ctx, mixed, params, origin, recipe)
    if not isinstance(base_policy, CategoricalMLPPolicy):
        raise InputError(f"the {kind} perturbation needs discrete or Gaussian actions", field="recipe")
    if kind == "epsilon":
        mixed = MixedCategoricalPolicy(**config, epsilon=origin["value"])
    else:  # favour: one action, picked from the member's name
        mixed = MixedCategoricalPolicy(**config, favoured_action=seed % base_policy.num_actions, favour=origin["value"])
    return _policy_bundle(path, ctx, mixed, params, origin, recipe)


def remeasure_zoo(
    source: Path,
    base: SuiteContext,
    ctx: SuiteContext,
    out: Path,
    seed: int = 0,
    progress: Callable[[str], None] = lambda message: None,
) -> ZooManifest:
    """A copy of the zoo in `source` (measured on suite `base`) for suite `ctx`, which differs
    only in its assessment: every member's assessment behaviour and fingerprint are measured
    anew; its deployment sample, Monte Carlo J and split are kept. Resumable like a build."""
    import shutil

    source, out = Path(source), Path(out)
    manifest = read_manifest(source)
    check_zoo_fits(manifest, base, source)
    if base.loaded.suite.deployment != ctx.loaded.suite.deployment:
        raise InputError(
            f"deploys differently from {base.loaded.path}: a zoo's Monte Carlo J carries over only "
            "between suites that differ in their assessment",
            file=str(ctx.loaded.path),
            field="deployment",
        )
    with _locked(out):
        path = out / MANIFEST
        identity = {
            "suite": ctx.loaded.suite.name,
            "protocol_sha256": ctx.loaded.protocol_sha256,
            "recipe": manifest.recipe,
            "remeasured_from": source.name,
        }
        if path.exists():
            new = read_manifest(out)
            if new.identity() != identity:
                raise InputError("holds another zoo; choose another folder", file=str(path), field="protocol_sha256")
        else:
            new = ZooManifest.model_validate({"format": ZOO_FORMAT, **identity, "seed": seed, "members": {}})
        if not (out / "policies").exists():
            shutil.copytree(source / "policies", out / "policies")
        key = jax.random.PRNGKey(seed)
        for index, (name, member) in enumerate(sorted(manifest.members.items())):
            if name in new.members:
                continue
            bundle = member_bundle(out, manifest, name)
            from evagate.evaluation.measure import measure_behaviour, measure_fingerprint

            behaviour = measure_behaviour(bundle, ctx, jax.random.fold_in(key, index))
            record = member_record(source, manifest, name).with_assessment(
                behaviour.start_obs,
                np.asarray(behaviour.mean_returns, np.float64),
                measure_fingerprint(bundle, behaviour.start_obs),
            )
            measurement = out / "measurements" / f"{name}.npz"
            save_measurement(measurement, record)
            new.members[name] = member.model_copy(
                update={
                    "measurement_sha256": file_sha256(measurement),
                    "assessment_returns": [float(x) for x in record.assessment_returns],
                }
            )
            write_manifest(out, new)
            progress(f"remeasured {len(new.members)} of {len(manifest.members)}: {name}")
        return new
