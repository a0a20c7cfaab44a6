"""`evagate train`'s driver: runs `make_train` in chunks of updates over vmapped seeds, checkpoints
the complete training state atomically after each chunk, resumes from it bit-identically, logs
metrics, and writes one bundle per seed: the predictor-policy pair, or the policy alone where the run
kept no predictor data. No printing: progress goes to a callback.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import (
    Bundle,
    orbax_checkpointer,
    quiet_orbax,
    save_orbax_atomic,
)
from evagate.errors import CheckpointError, InputError, RuntimeFailure
from evagate.evaluation.measure import SuiteContext
from evagate.evaluation.rollouts import require_jittable
from evagate.runtime.atomic import (
    exclusive_lock,
    hidden_sibling,
    refuse_foreign_folder,
    remove_staging_leftovers,
    write_text_atomic,
)
from evagate.runtime.memory import release_freed_heap
from evagate.train.artifacts import sweep_summary, write_learning_curves, write_seed_bundle
from evagate.train.config import TrainConfig, TrainSpec
from evagate.train.eva_a2c import TrainFns, make_train
from evagate.train.population import is_population_update
from evagate.train.sharding import is_writer, to_devices, to_host
from evagate.train.state import RunnerState

CHECKPOINT = "checkpoint"
METRICS = "metrics.jsonl"
CURVES = "curves.png"
SUMMARY = "summary.md"


# Continuous control (Brax): PureJaxRL's continuous network (2x256 tanh) and its Brax entropy
# coefficient (0), the paper's D.2 rollout length (10 steps), and a CPU-sized batch: D.2's 2048
# envs are `--envs 2048`. With 1000-step episodes, (s_D, g(h_D)) pairs arrive at N * T / H_D per
# update (2.6 at 256 x 10), so the buffer spans more policies and the predictor starts earlier
# than on MinAtar, episodes are staggered (TrainConfig.stagger_episodes), and a return is paired
# with the Xi_A of the policy at its discount centre (TrainConfig.assessment_pairing). The learning rate
# is chosen in benchmarks/results/brax.md.
CONTINUOUS_DEFAULTS: dict[str, Any] = dict(
    num_envs=256,
    num_steps=10,
    hidden=256,
    lr=3e-3,
    ent_coef=0.0,
    stagger_episodes=True,
    buffer_policies=128,
    warmup_samples=256,
    assessment_pairing="centre",
)


def config_for_suite(ctx: SuiteContext, **overrides: Any) -> TrainConfig:
    """TrainConfig with the suite's horizons, discounts and M, the action space's defaults, then
    the caller's overrides."""
    suite = ctx.loaded.suite
    family = CONTINUOUS_DEFAULTS if ctx.deployment.action_space.kind == "continuous" else {}
    return replace(
        TrainConfig(
            gamma=suite.deployment.gamma,
            deployment_horizon=suite.deployment.horizon,
            assessment_horizon=suite.assessment.horizon,
            assessment_gamma=suite.assessment.gamma,
            rollouts_per_state=suite.assessment.rollouts_per_state,
            **family,
        ),
        **overrides,
    )


# Compiled training functions, shared by every run of one process with the same configuration
# and suite protocol (so a resumed run, or a test, does not compile again).
_COMPILED: dict[tuple, tuple[TrainFns, dict[Any, jax.stages.Wrapped]]] = {}


def clear_compiled_updates() -> None:
    """Forget every run's compiled update (a long-lived process that trains many configurations)."""
    _COMPILED.clear()


def train_fns(
    spec: TrainSpec, ctx: SuiteContext, frozen: Bundle | None
) -> tuple[TrainFns, dict[Any, jax.stages.Wrapped]]:
    require_jittable(ctx.deployment, "evagate train", str(ctx.loaded.path), "deployment.env")
    require_jittable(ctx.assessment, "evagate train", str(ctx.loaded.path), "assessment.env")
    cache_key = (spec.config, ctx.loaded.protocol_sha256, frozen.sha256 if frozen else None)
    if cache_key not in _COMPILED:
        params = frozen.predictor_params if frozen else None
        _COMPILED[cache_key] = (make_train(spec.config, ctx.deployment, ctx.assessment, ctx.start_states, params), {})
    return _COMPILED[cache_key]


def _seed_keys(spec: TrainSpec) -> jax.Array:
    """One key per cell; a sweep's betas share each seed's key (common random numbers, as if
    each cell were a run of its own)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray([cell["seed"] for cell in spec.cells]))


def initial_states(fns: TrainFns, keys: jax.Array) -> RunnerState:
    """One seed at a time, stacked. Under vmap, the orthogonal initializer's QR becomes a batched
    LAPACK custom call that XLA:CPU spreads over a parallel batch map, and that deadlocked on this
    2-core machine (gdb: jax::QrFactorization in jax::ParallelBatchMap, all workers idle)."""
    init = jax.jit(fns.init)
    states = [init(key) for key in keys]
    # Strongly typed, as a state restored from a checkpoint is (some environments' resets give
    # weakly typed scalars): a resumed run then calls the update compiled for the fresh one.
    stacked = lambda *leaves: jax.lax.convert_element_type(jnp.stack(leaves), leaves[0].dtype)
    return jax.tree_util.tree_map(stacked, *states)


@dataclass(frozen=True)
class Layout:
    """How a run's arrays lie on a mesh of devices `("seeds", "envs")`: every run (cell) on its own
    devices, and, where runs are fewer than devices, each run's environments split over several.
    `cells` lays out arrays with a leading cell axis, `envs` those with a cell and an env axis."""

    cells: Any  # NamedSharding, PartitionSpec("seeds")
    envs: Any  # NamedSharding, PartitionSpec("seeds", "envs")

    def of_state(self, state: RunnerState) -> RunnerState:
        """A sharding per leaf: the environments' arrays split on "envs", the rest on "seeds"."""
        on_cells = jax.tree_util.tree_map(lambda _: self.cells, state)
        on_envs = lambda tree: jax.tree_util.tree_map(lambda _: self.envs, tree)  # noqa: E731
        return on_cells.replace(env_state=on_envs(state.env_state), obs=self.envs, episodes=on_envs(state.episodes))


def check_device_count(devices: int) -> None:
    """This run (all its processes) has at least `devices` devices."""
    available = jax.devices()
    if devices > len(available):
        raise InputError(
            f"asks for {devices} devices, but this run has {len(available)} ({available[0].platform})",
            field="--devices",
        )


def run_layout(num_cells: int, num_envs: int, devices: int | None) -> Layout | None:
    """The layout of `num_cells` runs over `devices` devices (default: as many as divide the runs),
    or None for one device. Runs are split over devices first: each run's computation then stays on
    its devices, so a sharded run gives the single-device run's numbers. With fewer runs than
    devices, each run's `num_envs` environments are split too (XLA partitions the update and sums
    the gradients across devices, which rounds differently: tests/test_devices.py finds the same
    episodes and losses within 1e-4)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    # All processes' devices: in a multi-process run (evagate.train.sharding) the mesh spans them.
    available = jax.devices()
    if devices is None:
        devices = max(d for d in range(1, len(available) + 1) if num_cells % d == 0)
    check_device_count(devices)
    if num_cells % devices == 0:
        shape = (devices, 1)
    elif devices % num_cells == 0 and num_envs % (devices // num_cells) == 0:
        shape = (num_cells, devices // num_cells)
    else:
        raise InputError(
            f"{num_cells} runs (--seeds times the --beta values) of {num_envs} environments cannot be "
            f"split evenly over {devices} devices: the runs must divide the devices or the devices the "
            "runs, and then the environments too",
            field="--devices",
        )
    if devices == 1 and jax.process_count() == 1:
        return None
    if jax.process_count() > 1 and devices != len(available):
        raise InputError(
            f"a multi-process run shards over all {len(available)} devices, not {devices}", field="--devices"
        )
    mesh = Mesh(np.array(available[:devices]).reshape(shape), ("seeds", "envs"))
    return Layout(NamedSharding(mesh, PartitionSpec("seeds")), NamedSharding(mesh, PartitionSpec("seeds", "envs")))


def save_checkpoint(out: Path, state: RunnerState, progress: dict[str, Any]) -> None:
    import orbax.checkpoint as ocp

    save_orbax_atomic(
        out / CHECKPOINT,
        ocp.args.Composite(state=ocp.args.StandardSave(jax.device_get(state)), progress=ocp.args.JsonSave(progress)),
    )


def load_checkpoint(out: Path, template: RunnerState) -> tuple[RunnerState, dict[str, Any]]:
    path = (out / CHECKPOINT).absolute()
    ocp, checkpointer = orbax_checkpointer()
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), template)
    try:
        with quiet_orbax():
            restored = checkpointer.restore(
                path, ocp.args.Composite(state=ocp.args.StandardRestore(abstract), progress=ocp.args.JsonRestore())
            )
    except Exception:
        # Also the message for a run checkpointed by an evagate whose training state had other
        # shapes (the per-episode Xi_A in the buffer): such a run restarts, it cannot resume.
        raise CheckpointError(
            "training checkpoint is corrupt or does not match this run (a run checkpointed by "
            "another evagate version cannot resume: start it again in a new --out)",
            file=str(path),
        ) from None
    return restored["state"], restored["progress"]


def _resume_identity(run: dict[str, Any]) -> dict[str, Any]:
    """What a resumed run must share with the one it continues: the spec and the suite's protocol
    (deployment, assessment, start states). The gate section is not training's business, so a
    retuned threshold does not orphan a run, as it does not orphan a predictor."""
    return {"spec": run["spec"], "protocol_sha256": run["suite"]["protocol_sha256"]}


def predictor_never_started(out: Path, spec: TrainSpec) -> list[str]:
    """One line per run whose co-learned predictor (and so its penalty) never started: its buffer
    never held `warmup_samples` Monte Carlo pairs. With long episodes and few envs the m newest
    updates can hold fewer pairs than that, whatever the budget (docs/training.md, 'Training on Brax')."""
    config = spec.config
    if not config.fits_predictor:  # no predictor was to start
        return []
    rows = _read_metrics(Path(out), config.num_updates)
    lines = []
    for cell in spec.cells:
        mine = [r for r in rows if all(r.get(name) == value for name, value in cell.items())]
        if mine and not any(r["predictor_active"] for r in mine):
            held = max(int(r.get("buffer_pairs", 0)) for r in mine)
            label = ", ".join(f"{name} {value:g}" for name, value in cell.items())
            lines.append(
                f"the predictor never started ({label}): its buffer held at most {held} of the "
                f"{config.warmup_samples} Monte Carlo pairs it waits for (each update adds one per finished "
                "episode; the newest buffer_policies updates count): use more --envs, or more steps if "
                "it was still filling"
            )
    return lines


def check_finite_policies(state: RunnerState, updates: int, out: Path) -> None:
    """A policy whose parameters became NaN or infinite (a learning rate too large for its
    gradients) is a failed run, not a bundle: its loss can stay finite for the update that broke it."""
    leaves = jax.tree_util.tree_leaves(state.policy_params)
    if not all(np.all(np.isfinite(leaf)) for leaf in leaves):
        raise RuntimeFailure(
            f"the policy's parameters became NaN or infinite by update {updates} (a smaller --lr may help)",
            file=str(out),
        )


def _read_metrics(out: Path, upto: int) -> list[dict[str, Any]]:
    path = out / METRICS
    if not path.exists():
        return []
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return [row for row in rows if row["update"] < upto]  # rows after the checkpoint are redone
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError) as exc:
        raise InputError(f"is not a training run's metrics ({exc})", file=str(path)) from None


def _metric_rows(metrics: dict[str, np.ndarray], cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Chunk metrics `[cells, updates]` -> one JSON row per (cell, update)."""
    rows = []
    names = sorted(metrics)
    num_updates = metrics["update"].shape[1]
    for c, cell in enumerate(cells):
        for u in range(num_updates):
            row = {name: float(metrics[name][c, u]) for name in names}
            row["update"] = int(row["update"])
            rows.append({**row, **cell})
    return rows


def _frozen_predictor(spec: TrainSpec, ctx: SuiteContext) -> Bundle | None:
    """The pre-trained predictor a run with a frozen predictor is given, checked against the suite."""
    if spec.frozen_predictor is None:
        return None
    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import check_predictor_fits

    frozen = load_bundle(spec.frozen_predictor)
    check_predictor_fits(frozen, ctx)
    assert frozen.predictor is not None  # check_predictor_fits refuses a bundle without one
    if frozen.predictor.kind != "transformer":
        raise CheckpointError(
            "a frozen predictor for training must be a transformer",
            file=str(frozen.path),
            field="metadata.predictor.kind",
        )
    return frozen


def _run_identity(spec: TrainSpec, ctx: SuiteContext) -> dict[str, Any]:
    """What a run is (its spec and suite), as its checkpoint records it."""
    return {
        "spec": spec.to_json(),
        "suite": {
            "name": ctx.loaded.suite.name,
            "sha256": ctx.loaded.sha256,
            "protocol_sha256": ctx.loaded.protocol_sha256,
        },
    }


def _resumed(out: Path, resume: bool, state: RunnerState, run_json: dict[str, Any]) -> tuple[RunnerState, int]:
    """The run's state and updates done: the initial state, or the checkpoint's where `out` holds one."""
    if not (out / CHECKPOINT).exists():
        return state, 0
    if not resume:
        raise InputError(
            "holds a training run already: pass --resume to continue it, or choose another --out", file=str(out)
        )
    state, progress = load_checkpoint(out, state)
    differs = _identity_differences(
        _resume_identity(progress["run"]), _resume_identity(json.loads(json.dumps(run_json)))
    )
    if differs:
        shown = ", ".join(differs[:4]) + (", ..." if len(differs) > 4 else "")
        raise InputError(
            f"was started with another {shown}; it cannot be resumed with these",
            file=str(out / CHECKPOINT),
            field="progress.run",
        )
    return state, int(progress["updates"])


def _identity_differences(saved: dict[str, Any], asked: dict[str, Any], prefix: str = "") -> list[str]:
    """Where two run identities differ, as readable names: `protocol_sha256` is the suite's
    protocol, `spec.config.lr` the setting `lr`, `spec.seed` the seed."""
    names = {"protocol_sha256": "suite protocol (deployment, assessment or start states)"}
    out = []
    for key in sorted(set(saved) | set(asked)):
        path = f"{prefix}{key}"
        a, b = saved.get(key), asked.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(_identity_differences(a, b, f"{path}."))
            continue
        label = names.get(path, path.removeprefix("spec.config.").removeprefix("spec."))
        out.append(f"{label} ({a!r}, not {b!r})" if not isinstance(a, dict | list) else label)
    return out


def compile_then_release(*programs: jax.stages.Lowered) -> None:
    """Compile each program ahead of its first call (its jitted function keeps the executable),
    then return the compiler's freed memory, so the buffers of the run do not sit beside it."""
    for program in programs:
        program.compile()
    release_freed_heap()


def _chunk_runner(
    fns: TrainFns,
    chunks: dict[Any, jax.stages.Wrapped],
    config: TrainConfig,
    betas: jax.Array | None,
    options: dict[str, Any],
    layout: Layout | None = None,
) -> Callable[[RunnerState, int, int], tuple[RunnerState, dict[str, jax.Array]]]:
    """`run(state, first_update, length)`: one jitted, seed-vmapped update called `length` times, so
    each update's metrics reach the host and a checkpoint can fall between any two. (The XLA:CPU
    hangs first blamed on a scan over updates were the vmapped initializer's QR; see `initial_states`.)
    `layout`: the devices the state lies on (None: one device)."""
    key = (tuple(sorted(options.items())), layout)  # one jit each: a sweep's call (with betas) traces its own
    jitted: dict[str, jax.stages.Wrapped] = {}

    def compile_first(state: RunnerState) -> None:
        # The state is donated: XLA updates it in place instead of copying every buffer (the
        # predictor's data among them) into a fresh one each update. Where a host copy still views a
        # buffer, JAX copies that one instead, so a checkpoint being written is never overwritten.
        # Laid out over devices, the outputs keep the inputs' layout (XLA may pick an equivalent
        # one that is not equal, and the update would compile again).
        parts: dict[str, Callable | None] = {"update": fns.update, "population": fns.population_round}
        for name, function in parts.items():
            if function is None:
                continue
            if (name, key) not in chunks:
                out: Any = None  # one device: XLA's choice
                if layout is not None:
                    out = (layout.of_state(state), layout.cells) if name == "update" else layout.of_state(state)
                sharded = {} if out is None else {"out_shardings": out}
                chunks[name, key] = jax.jit(jax.vmap(function), compiler_options=options, donate_argnums=0, **sharded)
            jitted[name] = chunks[name, key]
        update_args = (state,) if betas is None else (state, betas)
        population = [jitted["population"].lower(state)] if "population" in jitted else []
        compile_then_release(jitted["update"].lower(*update_args), *population)

    def run(state: RunnerState, first_update: int, length: int) -> tuple[RunnerState, dict[str, jax.Array]]:
        if not jitted:
            compile_first(state)
        step = jitted["update"]
        history = []
        for index in range(first_update, first_update + length):
            if "population" in jitted and is_population_update(config, index):
                state = jitted["population"](state)
            state, metrics = step(state) if betas is None else step(state, betas)
            jax.block_until_ready(state)  # one execution in flight at a time (see above)
            history.append(metrics)
        return state, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=1), *history)

    return run


def _write_results(
    fns: TrainFns,
    spec: TrainSpec,
    ctx: SuiteContext,
    out: Path,
    host_state: RunnerState,
    rows: list[dict[str, Any]],
    run_json: dict[str, Any],
    options: dict[str, Any],
) -> None:
    """A finished run's learning curves, one bundle per cell, and a sweep's summary. Each bundle
    records the XLA options its update was compiled with (they set its rounding)."""
    write_learning_curves(rows, out / CURVES)
    for i, cell in enumerate(spec.cells):
        training = {**json.loads(json.dumps(run_json["spec"])), "compiler_options": options}
        if "beta" in cell:  # the cell's own beta, and the sweep it came from
            training["config"]["beta"] = cell["beta"]
        cell_state = jax.tree_util.tree_map(lambda x: x[i], host_state)
        write_seed_bundle(fns, ctx, cell_state, cell["seed"], spec.cell_bundle(out, cell), training)
    if spec.betas:
        write_text_atomic(out / SUMMARY, sweep_summary(rows, spec, ctx.loaded.suite.name))


def run_training(
    spec: TrainSpec,
    ctx: SuiteContext,
    out: Path,
    resume: bool = False,
    on_progress: Callable[[int, int, list[dict[str, Any]]], None] | None = None,
    stop_after: int | None = None,
    devices: int | None = 1,
    compiler_options: dict[str, Any] | None = None,
) -> list[Path]:
    """Train `spec.num_seeds` seeds together; return the bundle paths (one per seed).

    `stop_after` ends the run after that many updates in total (as a kill would, but cleanly,
    after a checkpoint): a later call with `resume=True` continues it. `devices` shards the seeds
    over that many local devices (None: all that divide the seeds); it is not part of the run's
    identity, so a run may resume on another number of devices. `compiler_options` replaces the
    XLA options the update is compiled with (None: `TrainFns.compiler_options`; {}: XLA's defaults);
    they change its speed and its rounding, not what it computes, so they are not part of the
    identity either."""
    out = Path(out)
    refuse_foreign_folder(out, CHECKPOINT, frozenset(), "a training run's")
    # One writer per run folder: a second `train` into it is refused, not interleaved.
    lock = exclusive_lock(hidden_sibling(out.absolute(), "lock"), "trained", str(out)) if is_writer() else None
    with lock or contextlib.nullcontext():
        for folder in {out, *(spec.cell_bundle(out, cell).parent for cell in spec.cells)}:
            remove_staging_leftovers(folder)
        return _run_training(spec, ctx, out, resume, on_progress, stop_after, devices, compiler_options)


def _run_training(
    spec: TrainSpec,
    ctx: SuiteContext,
    out: Path,
    resume: bool,
    on_progress: Callable[[int, int, list[dict[str, Any]]], None] | None,
    stop_after: int | None,
    devices: int | None,
    compiler_options: dict[str, Any] | None,
) -> list[Path]:
    if devices is not None and (not isinstance(devices, int) or devices < 1):
        raise InputError(f"must be a count of at least 1, not {devices!r}", field="--devices")
    frozen = _frozen_predictor(spec, ctx)
    if spec.betas and spec.config.beta != max(spec.betas):
        raise ValueError("a sweep's config.beta must be its largest beta")
    fns, chunks = train_fns(spec, ctx, frozen)
    cells = spec.cells
    run_json = _run_identity(spec, ctx)
    state, done_updates = _resumed(out, resume, initial_states(fns, _seed_keys(spec)), run_json)
    layout = run_layout(len(cells), spec.config.num_envs, devices)
    betas = jnp.asarray([cell["beta"] for cell in cells], jnp.float32) if spec.betas else None
    if layout is not None:
        state = to_devices(state, layout.of_state(state))
        betas = to_devices(betas, layout.cells) if betas is not None else None
    writer = is_writer()
    out.mkdir(parents=True, exist_ok=True)
    rows = _read_metrics(out, done_updates)
    total = spec.config.num_updates
    last = min(total, stop_after) if stop_after is not None else total
    options = fns.compiler_options if compiler_options is None else compiler_options
    run_chunk = _chunk_runner(fns, chunks, spec.config, betas, options, layout)
    host_state = None
    while done_updates < last:
        length = min(spec.checkpoint_every, last - done_updates)
        state, metrics = run_chunk(state, done_updates, length)
        metrics = to_host(metrics)
        if not np.all(np.isfinite(metrics["loss"])):
            raise RuntimeFailure(
                f"the training loss became NaN or infinite before update {done_updates + length}", file=str(out)
            )
        done_updates += length
        rows.extend(_metric_rows(metrics, cells))
        host_state = to_host(state)  # every process takes part in the gather; one writes
        check_finite_policies(host_state, done_updates, out)
        if writer:
            # The metrics first: rows past the checkpoint are dropped on resume and redone, so a kill
            # between the two writes loses none (the other order would lose this chunk's rows).
            write_text_atomic(out / METRICS, "".join(json.dumps(row) + "\n" for row in rows))
            save_checkpoint(out, host_state, {"run": run_json, "updates": done_updates})
        if on_progress:
            on_progress(done_updates, total, rows)
    if done_updates < total:
        return []
    if host_state is None:  # nothing left to train (a finished run, resumed): every process gathers
        host_state = to_host(state)
    if writer:
        _write_results(fns, spec, ctx, out, host_state, rows, run_json, options)
    return [spec.cell_bundle(out, cell) for cell in cells]
