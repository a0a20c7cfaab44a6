"""Bundle checkpoints (`NAME.ckpt/`): orbax items for the policy and predictor parameters and one
JSON metadata item (docs/contracts.md, 'Bundle').

Loading never executes what it reads: the networks are rebuilt from the metadata's `kind` and
`config`, and every array is checked against the SHA-256 the metadata holds, because orbax
restores a bit-flipped array silently. Writes go to a temporary sibling and are renamed into
place, so an interrupted save never leaves a half-written bundle where a good one was.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evagate.bundle_metadata import (  # noqa: F401  (re-exported: the bundle's names)
    FORMAT_VERSION,
    ITEMS,
    MAX_METADATA_BYTES,
    ArrayRecord,
    BundleKind,
    BundleMetadata,
    NetworkSpec,
    SuiteRef,
    TrainingRecord,
    content_sha256,
    read_metadata,
)
from evagate.envs.base import ActionSpace
from evagate.errors import CheckpointError, InputError
from evagate.nets.kinds import ConfigFieldError, KindFailedToLoad, KindNotInstalled, policy_from_config
from evagate.nets.policy import Policy
from evagate.nets.predictor import Predictor, predictor_from_config
from evagate.runtime.atomic import exclusive_lock, hidden_sibling, named_write_failure, rename_new, swap_into_place
from evagate.runtime.provenance import library_versions
from evagate.runtime.safe_files import check_tree

# An item's files beyond its arrays' bytes: orbax's own metadata, manifests and commit markers
# (kilobytes on the shipped bundles).
ITEM_OVERHEAD_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class Bundle:
    path: Path
    metadata: BundleMetadata
    policy: Policy | None
    policy_params: dict[str, Any] | None
    predictor: Predictor | None
    predictor_params: dict[str, Any] | None

    @property
    def sha256(self) -> str:
        return self.metadata.content_sha256


def _flatten(tree: dict[str, Any], prefix: str) -> dict[str, np.ndarray]:
    flat: dict[str, np.ndarray] = {}
    for key in sorted(tree):
        value = tree[key]
        name = f"{prefix}/{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name))
        else:
            flat[name] = np.asarray(value)
    return flat


def _array_name(item: str, key_path: tuple) -> str:
    """`_flatten`'s name for a leaf of a nested dict: ITEM/KEY/.../KEY."""
    return "/".join([item, *(str(getattr(entry, "key", entry)) for entry in key_path)])


def _array_record(array: np.ndarray) -> ArrayRecord:
    array = np.ascontiguousarray(array)
    sha = hashlib.sha256(f"{array.dtype.str}|{list(array.shape)}|".encode())
    sha.update(array.tobytes())
    return ArrayRecord(sha256=sha.hexdigest(), shape=list(array.shape), dtype=array.dtype.str)


def make_metadata(
    *,
    bundle_kind: BundleKind,
    env: dict[str, str],
    observation_shape: tuple[int, ...],
    action_space: ActionSpace,
    policy: Policy | None = None,
    policy_params: dict[str, Any] | None = None,
    predictor: Predictor | None = None,
    predictor_params: dict[str, Any] | None = None,
    suite: SuiteRef | None = None,
    training: dict[str, Any] | None = None,
    calibration: dict[str, Any] | None = None,
) -> BundleMetadata:
    arrays: dict[str, np.ndarray] = {}
    for item, params in (("policy", policy_params), ("predictor", predictor_params)):
        if params is not None:
            arrays.update(_flatten(_to_numpy(params), item))
    metadata = BundleMetadata(
        format_version=FORMAT_VERSION,
        bundle_kind=bundle_kind,
        env=env,
        observation_shape=list(observation_shape),
        action_space=action_space.to_json(),
        policy=NetworkSpec(kind=policy.kind, config=policy.config()) if policy else None,
        predictor=NetworkSpec(kind=predictor.kind, config=predictor.config()) if predictor else None,
        suite=suite,
        training=training,
        calibration=calibration,
        versions=library_versions(),
        arrays={name: _array_record(array) for name, array in arrays.items()},
    )
    return metadata.model_copy(update={"content_sha256": content_sha256(metadata)})


def with_calibration(
    metadata: BundleMetadata, calibration: dict[str, Any], suite: SuiteRef | None = None
) -> BundleMetadata:
    """The same bundle metadata with another calibration record, and with `suite` as the suite it
    is calibrated for when given (a transfer); the content hash is recomputed."""
    update: dict[str, Any] = {"calibration": calibration, "content_sha256": ""}
    if suite is not None:
        update["suite"] = suite
    updated = metadata.model_copy(update=update)
    return updated.model_copy(update={"content_sha256": content_sha256(updated)})


def _to_numpy(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {key: _to_numpy(value) for key, value in tree.items()}
    return np.asarray(tree)


ORBAX_FAILURE_GRACE_S = 0.5


@contextlib.contextmanager
def quiet_orbax() -> Iterator[None]:
    """Silence orbax/absl/tensorstore while they work: a failed restore can print thousands of
    lines, and the user must see one."""
    loggers = [logging.getLogger(name) for name in ("absl", "orbax", "jax")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    saved_fd = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    except Exception:
        # A failed read leaves tensorstore's reads in flight; each then posts its result to the
        # event loop orbax has closed and prints a traceback. They end within milliseconds: wait
        # for them while stderr is still silenced.
        time.sleep(ORBAX_FAILURE_GRACE_S)
        raise
    finally:
        os.dup2(saved_fd, 2)
        os.close(saved_fd)
        os.close(devnull)
        for logger, level in zip(loggers, levels, strict=False):
            logger.setLevel(level)


def orbax_checkpointer():
    """An orbax checkpointer that acts for this process alone. In a multi-process run
    (evagate.train.sharding) orbax would otherwise wait at barriers for every process, while evagate
    decides itself who writes (process 0) and every process reads on its own."""
    import jax
    import orbax.checkpoint as ocp

    me = jax.process_index()
    alone = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
    handler = ocp.CompositeCheckpointHandler(composite_options=ocp.CompositeOptions(multiprocessing_options=alone))
    return ocp, ocp.Checkpointer(handler, multiprocessing_options=alone)


def save_orbax_atomic(path: Path, composite: Any, replace: bool = True) -> None:
    """Save orbax Composite items to a temporary sibling of `path`, then rename it into place
    (replacing what was there only once the new one is complete; with `replace` False, only if
    nothing is there by then: FileExistsError otherwise)."""
    _, checkpointer = orbax_checkpointer()
    path = Path(path).absolute()
    staging = hidden_sibling(path, f"tmp-{uuid.uuid4().hex[:8]}")
    try:
        with quiet_orbax():
            checkpointer.save(staging, composite)
        if replace:
            swap_into_place(staging, path)
        else:
            rename_new(staging, path)
    finally:
        # orbax stages into its own `<staging>.orbax-checkpoint-tmp*` first: remove those too.
        for leftover in path.parent.glob(f"{staging.name}*"):
            shutil.rmtree(leftover, ignore_errors=True)


@contextlib.contextmanager
def bundle_write_lock(path: str | Path) -> Iterator[None]:
    """Keep other evagate processes from writing the bundle at `path` for the block (a read, a
    change and a write back, as in-place `calibrate` does, then loses no one's record)."""
    path = Path(path).absolute()
    with exclusive_lock(hidden_sibling(path, "lock"), "written", str(path)):
        yield


def save_bundle(
    path: str | Path,
    metadata: BundleMetadata,
    *,
    policy_params: dict[str, Any] | None = None,
    predictor_params: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a bundle atomically. Refuses to replace an existing path unless `overwrite`."""
    path = Path(path).absolute()
    if path.exists() and not overwrite:
        raise CheckpointError("already exists (pass --overwrite to replace it)", file=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    ocp, _ = orbax_checkpointer()
    items: dict[str, Any] = {"metadata": ocp.args.JsonSave(metadata.model_dump(mode="json"))}
    for item, params in (("policy", policy_params), ("predictor", predictor_params)):
        if params:  # a parameter-free network (the uniform policy) has no item: orbax cannot save an empty one
            items[item] = ocp.args.StandardSave(_to_numpy(params))
    try:
        with named_write_failure(path):
            save_orbax_atomic(path, ocp.args.Composite(**items), replace=overwrite)
    except FileExistsError:  # another writer made it while this one was writing
        raise CheckpointError("already exists (pass --overwrite to replace it)", file=str(path)) from None
    return path


def _restore(checkpointer, ocp, path: Path, item: str, restore_args) -> Any:
    try:
        with quiet_orbax():
            return checkpointer.restore(path.absolute(), ocp.args.Composite(**{item: restore_args}))[item]
    except Exception:
        raise CheckpointError(
            f"corrupt or truncated checkpoint: item '{item}' could not be restored", file=str(path)
        ) from None


def _check_stored_layout(path: Path, item: str, records: dict[str, ArrayRecord]) -> None:
    """The item's arrays as stored (orbax's metadata, read without the data) are the ones the
    validated metadata lists, by name, dtype and number of elements, so restoring allocates no more
    than the metadata's sizes, which `read_metadata` bounds. (Orbax reports a stored scalar as shape
    (); the exact shapes are checked with the contents, by each array's SHA-256.)"""
    import jax
    import orbax.checkpoint as ocp

    try:
        with quiet_orbax():
            tree = ocp.StandardCheckpointHandler().metadata(path.absolute() / item)
        stored = {
            _array_name(item, key_path): (tuple(int(n) for n in leaf.shape), np.dtype(leaf.dtype).str)
            for key_path, leaf in jax.tree_util.tree_leaves_with_path(getattr(tree, "tree", tree))
        }
    except Exception:
        raise CheckpointError(
            f"corrupt or truncated checkpoint: item '{item}' could not be restored", file=str(path)
        ) from None
    listed = {name: (tuple(record.shape), np.dtype(record.dtype).str) for name, record in records.items()}
    size = lambda layout: None if layout is None else (math.prod(layout[0]), layout[1])
    for name in sorted(set(stored) | set(listed)):
        if size(stored.get(name)) != size(listed.get(name)):
            raise CheckpointError(
                f"stores {stored.get(name, 'no such array')} where its metadata lists {listed.get(name, 'none')} "
                "(shape, dtype)",
                file=str(path),
                field=name,
            )


def _check_named_arrays(tree: Any, path: Path, item: str) -> None:
    """A restored item is what `save_bundle` writes: dicts keyed by names, numeric arrays at the
    leaves (orbax would also restore lists, scalars of Python objects, or nothing)."""
    stack = [(tree, item)]
    while stack:
        node, name = stack.pop()
        if isinstance(node, dict):
            stack.extend((child, f"{name}/{key}") for key, child in node.items() if isinstance(key, str))
            if not all(isinstance(key, str) for key in node):
                raise CheckpointError("holds keys that are not names", file=str(path), field=name)
        elif not (isinstance(node, np.ndarray) and node.dtype.kind in "biuf"):
            raise CheckpointError(
                f"holds a {type(node).__name__} where a numeric array belongs", file=str(path), field=name
            )


def load_bundle(path: str | Path) -> Bundle:
    """Load and verify a bundle. Raises `CheckpointError` naming the file and the field."""
    path = Path(path)
    if not os.path.lexists(path):
        raise CheckpointError("no such checkpoint", file=str(path))
    metadata = read_metadata(path)  # checked against its content hash; the arrays are checked below
    ocp, checkpointer = orbax_checkpointer()

    restored: dict[str, dict[str, Any] | None] = {}
    for item in ITEMS:
        expected = {name for name in metadata.arrays if name.startswith(f"{item}/")}
        if not expected:
            restored[item] = {} if getattr(metadata, item) is not None else None  # parameter-free network
            continue
        records = {name: metadata.arrays[name] for name in expected}
        try:  # what orbax parses whole (its own _METADATA among them) stays within the arrays' listed size
            check_tree(
                path / item,
                max_bytes=sum(record.nbytes for record in records.values()) + ITEM_OVERHEAD_BYTES,
                what=f"bundle's {item} item",
            )
        except InputError as exc:
            raise CheckpointError(exc.message, file=str(path), field=item) from None
        _check_stored_layout(path, item, records)
        params = _restore(checkpointer, ocp, path, item, ocp.args.StandardRestore())
        _check_named_arrays(params, path, item)
        flat = _flatten(params, item)
        if set(flat) != expected:
            raise CheckpointError(
                f"holds arrays {sorted(flat)} but its metadata lists {sorted(expected)}", file=str(path), field=item
            )
        for name, array in flat.items():
            if _array_record(array) != metadata.arrays[name]:
                raise CheckpointError(
                    "array fails its SHA-256 check (the file was modified or damaged)", file=str(path), field=name
                )
        restored[item] = params

    def rebuild(spec: NetworkSpec | None, factory, field: str):
        if spec is None:
            return None
        try:
            network = factory(spec.kind, spec.config)
            hash(network)  # compiled functions are cached by network: a config of lists or dicts cannot be
            return network
        except KindNotInstalled as missing:
            # The name comes from the bundle, which may be hostile: named, but no command to run.
            raise CheckpointError(
                f"policy kind '{missing.kind}' is not installed: it names the package '{missing.distribution}' "
                "(entry-point group evagate.policy_kinds; install it only from a source you trust)",
                file=str(path),
                field=f"metadata.{field}.kind",
            ) from None
        except KindFailedToLoad as failed:
            raise CheckpointError(str(failed), file=str(path), field=f"metadata.{field}.kind") from None
        except ConfigFieldError as wrong:
            raise CheckpointError(str(wrong), file=str(path), field=f"metadata.{field}.config.{wrong.name}") from None
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(
                f"unknown {field} kind '{spec.kind}' or configuration", file=str(path), field=f"metadata.{field}"
            ) from None

    policy = rebuild(metadata.policy, policy_from_config, "policy")
    check = getattr(policy, "check_params", None)  # a kind whose arrays hold more than numbers (an ONNX graph)
    if check is not None:
        try:
            check(restored["policy"])
        except KeyError as missing:
            raise CheckpointError(f"has no array {missing}", file=str(path), field="policy/model") from None
        except (TypeError, ValueError) as refused:
            raise CheckpointError(str(refused), file=str(path), field="policy/model") from None
    return Bundle(
        path=path,
        metadata=metadata,
        policy=policy,
        policy_params=restored["policy"],
        predictor=rebuild(metadata.predictor, predictor_from_config, "predictor"),
        predictor_params=restored["predictor"],
    )


def _plain(value: Any) -> Any:
    """A numpy scalar (or a tuple or list of them) as the Python number JSON gives back."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, list)):
        return type(value)(_plain(item) for item in value)
    return value


def from_params(
    kind: str,
    config: dict[str, Any],
    params: dict[str, Any],
    *,
    env: str,
    out: str | Path,
    assessment_env: str | None = None,
    made_by: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Bundle:
    """A policy bundle from a kind, its config and its parameters, in one call: the policy is
    rebuilt from `kind` and `config` as a loader would, `params` must have exactly the arrays and
    shapes the kind's `init` makes, and the environment `env` (the deployment environment it was
    trained for) gives the observation shape and action space. Written to `out` atomically and
    read back, so the bundle returned is the one every command will load. `made_by` is recorded as
    the bundle's training record (e.g. where the weights came from)."""
    import jax

    from evagate.envs.registry import make_env

    where = {"file": str(out)}
    config = {name: _plain(value) for name, value in config.items()}  # numpy scalars, as JSON will hold them
    try:
        policy = policy_from_config(kind, config)
    except ConfigFieldError as wrong:
        raise InputError(str(wrong), **where, field=f"config.{wrong.name}") from None
    except KindNotInstalled as missing:
        raise InputError(
            f"policy kind '{kind}' is not installed (pip install {missing.distribution})", **where
        ) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"policy kind '{kind}' does not take this config ({exc})", **where, field="config") from None
    adapter = make_env(env)
    observation_shape = tuple(int(n) for n in config.get("observation_shape", adapter.observation_shape))
    if observation_shape != tuple(adapter.observation_shape):
        raise InputError(
            f"the policy reads observations {list(observation_shape)}, {env} gives {list(adapter.observation_shape)}",
            **where,
            field="observation_shape",
        )
    expected = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    arrays = _to_numpy(params)
    layout = jax.tree_util.tree_map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), expected)
    want = {name: tuple(a.shape) for name, a in _flatten(layout, "policy").items()}
    got = {name: tuple(a.shape) for name, a in _flatten(arrays, "policy").items()}
    for name in sorted(set(want) | set(got)):
        if want.get(name) != got.get(name):
            problem = (
                "missing" if name not in got else "not one of the kind's" if name not in want else f"shaped {got[name]}"
            )
            raise InputError(f"array {name} is {problem} (the kind wants {want.get(name)})", **where, field="params")
    for name, array in _flatten(arrays, "policy").items():
        if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
            raise InputError(f"array {name} holds NaN or infinite values", **where, field="params")
    if assessment_env is not None and assessment_env != env:
        assessed = make_env(assessment_env)
        if (tuple(assessed.observation_shape), assessed.action_space) != (
            tuple(adapter.observation_shape),
            adapter.action_space,
        ):
            acts = lambda space: f"{space.n} actions" if space.kind == "discrete" else f"actions {list(space.shape)}"
            raise InputError(
                f"{assessment_env} gives observations {list(assessed.observation_shape)} and "
                f"{acts(assessed.action_space)}; the policy is for {env}'s {list(adapter.observation_shape)} "
                f"and {acts(adapter.action_space)}",
                field="--assessment-env",
            )
    metadata = make_metadata(
        bundle_kind="policy",
        env={"deployment": env, "assessment": assessment_env or env},
        observation_shape=observation_shape,
        action_space=adapter.action_space,
        policy=policy,
        policy_params=arrays,
        training={"imported": made_by or {}},
    )
    save_bundle(out, metadata, policy_params=arrays, overwrite=overwrite)
    return load_bundle(out)
