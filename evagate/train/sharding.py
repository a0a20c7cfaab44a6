"""Multi-host training with JAX's own distributed runtime (`jax.distributed`): every process runs
the same program, the seeds are sharded over the devices of all processes, and process 0 writes.

On CPU the processes exchange data through gloo. `--coordinator auto` lets
`jax.distributed.initialize` detect the cluster (Slurm, Open MPI, Cloud TPU).
"""

from __future__ import annotations

import re
from typing import Any

from evagate.errors import InputError, RuntimeFailure

AUTO = "auto"
# A host name or IPv4 address, or an IPv6 address in brackets; then a port, in ASCII digits.
_ADDRESS = re.compile(
    r"(?:(?P<name>[A-Za-z0-9_.-]+)|\[(?P<ipv6>[0-9A-Fa-f:.]+(?:%[A-Za-z0-9_.-]+)?)\]):(?P<port>[0-9]{1,5})"
)


def check_address(coordinator: str) -> None:
    """`ADDR:PORT` (a host name, an IPv4 address or a bracketed IPv6 one, and a port 1..65535):
    anything else is bad input, before the runtime tries to reach it."""
    match = _ADDRESS.fullmatch(coordinator)
    if match is None or not 0 < int(match["port"]) < 65536:
        raise InputError(
            f"'{coordinator}' is not ADDR:PORT (a host and a port from 1 to 65535) or auto", field="--coordinator"
        )


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None) -> bool:
    """Join the cluster before JAX computes anything; returns whether this is a multi-process run."""
    if coordinator is None:
        if num_processes is not None or process_id is not None:
            raise InputError(
                "--num-processes and --process-id need --coordinator ADDR:PORT (or auto)", field="--coordinator"
            )
        return False
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        if coordinator == AUTO:
            jax.distributed.initialize()
        else:
            if num_processes is None or process_id is None:
                raise InputError(
                    "--coordinator ADDR:PORT needs --num-processes and --process-id", field="--coordinator"
                )
            if not 0 <= process_id < num_processes:
                raise InputError(f"--process-id {process_id} is not in [0, {num_processes})", field="--process-id")
            check_address(coordinator)
            jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
    except InputError:
        raise
    except Exception as exc:  # the runtime raises several types for an unreachable coordinator or a bad cluster
        raise RuntimeFailure(f"could not join the distributed run at {coordinator}: {exc}") from None
    return jax.process_count() > 1


def is_writer() -> bool:
    """Only process 0 writes checkpoints, metrics and bundles (the others hold the same values)."""
    import jax

    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """A (possibly multi-process) sharded pytree as full numpy arrays, on every process."""
    import jax

    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def to_devices(tree: Any, sharding) -> Any:
    """A host pytree, identical on every process, as global arrays laid out by `sharding` (one
    sharding for every leaf, or a pytree of them with `tree`'s structure)."""
    import jax
    import numpy as np

    def place(leaf, leaf_sharding):
        leaf = np.asarray(leaf)
        return jax.make_array_from_callback(leaf.shape, leaf_sharding, lambda index: leaf[index])

    if isinstance(sharding, jax.sharding.Sharding):
        return jax.tree_util.tree_map(lambda leaf: place(leaf, sharding), tree)
    return jax.tree_util.tree_map(place, tree, sharding)
