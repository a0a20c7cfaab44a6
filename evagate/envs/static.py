"""What can be checked about a suite's environments without building them, so `evagate suite
validate` answers without starting JAX.

`specs.json` (beside this file) records, for every gymnax and gridworld id and each Brax id on its
default backend, the observation shape,
the action space and the fields of one stored state, as the live adapters give them. It is
written by `python -m evagate.envs.record_specs`, and a test compares it with the live adapters
so the two cannot drift apart. The checks on stored states live here too, and the adapters call
them. Validating without JAX and running a suite therefore apply one rule. Ids without a static
spec (gymnasium, Brax on another backend) are checked by building their adapters.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from evagate.envs.base import ActionSpace, StoredStateError
from evagate.errors import EnvironmentSpecError

SPECS_PATH = Path(__file__).with_name("specs.json")


def check_state_fields(env_id: str, arrays: dict[str, np.ndarray], fields: dict[str, tuple[int, ...]]) -> int:
    """The stored-state arrays hold exactly `fields` (name -> shape of one state), with one
    leading axis of k states. -> k. Raises `StoredStateError`."""
    missing, extra = sorted(set(fields) - set(arrays)), sorted(set(arrays) - set(fields))
    if missing or extra:
        raise StoredStateError(f"stored states do not fit {env_id}: missing fields {missing}, unknown fields {extra}")
    k = next(iter(arrays.values())).shape[0]
    for name, shape in fields.items():
        value = np.asarray(arrays[name])
        if value.shape != (k, *shape):
            raise StoredStateError(f"field '{name}' has shape {list(value.shape)}, {env_id} needs {[k, *shape]}")
    return k


def check_grid_cells(env_id: str, size: int, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Gridworld cells `[k, 2]` from inline `[[row, col], ...]` lists or an .npz key `cell`, all
    inside the `size` x `size` grid. -> the cells as int32."""
    cells = arrays.get("cell", arrays.get("inline"))
    if cells is None:
        raise StoredStateError(f"needs an array 'cell' of [row, col] pairs (found {sorted(arrays)})")
    cells = np.asarray(cells)
    if cells.ndim != 2 or cells.shape[1] != 2:
        raise StoredStateError(f"a {env_id} state is [row, col]; got shape {list(cells.shape[1:])}")
    if not np.all(np.equal(np.round(cells), cells)):
        raise StoredStateError("grid cells must be whole numbers")
    for index, (row, col) in enumerate(cells.astype(int)):
        if not (0 <= row < size and 0 <= col < size):
            raise StoredStateError(f"state {index} ({row}, {col}) is outside the {size}x{size} grid of {env_id}")
    return cells.astype(np.int32)


@lru_cache(maxsize=1)
def _specs() -> dict[str, Any]:
    return json.loads(SPECS_PATH.read_text())


def static_spec(env_id: str) -> dict[str, Any] | None:
    return _specs().get(env_id)


def check_stored_states(env_id: str, arrays: dict[str, np.ndarray]) -> None:
    """`check_state_fields` or `check_grid_cells`, from `env_id`'s static spec."""
    spec = _specs()[env_id]
    if "grid_size" in spec:
        check_grid_cells(env_id, spec["grid_size"], arrays)
    else:
        check_state_fields(env_id, arrays, {name: tuple(shape) for name, shape in spec["state_fields"].items()})


def spaces_of(env: Any) -> dict[str, Any]:
    """A live adapter's spaces, in the form of a static spec."""
    return {"observation_shape": list(env.observation_shape), "action_space": env.action_space.to_json()}


def check_compatible(suite_path: str, deployment: dict[str, Any], assessment: dict[str, Any]) -> None:
    """A policy for M_D must run in M_A (section 3): the same observation and action spaces."""
    where = dict(file=suite_path, field="assessment.env")
    if list(assessment["observation_shape"]) != list(deployment["observation_shape"]):
        raise EnvironmentSpecError(
            f"observation shape {list(assessment['observation_shape'])} differs from the deployment "
            f"environment's {list(deployment['observation_shape'])}",
            **where,
        )
    if ActionSpace.from_json(assessment["action_space"]) != ActionSpace.from_json(deployment["action_space"]):
        raise EnvironmentSpecError("action space differs from the deployment environment's", **where)


def check_suite_environments(
    suite_path: str,
    deployment: dict[str, Any],
    assessment: dict[str, Any],
    stored_states: Callable[[dict[str, np.ndarray]], Any],
    arrays: dict[str, np.ndarray],
) -> Any:
    """A suite's environments fit together (`check_compatible`) and its start-state arrays fit the
    assessment environment: `stored_states(arrays)`, whose `StoredStateError` names the suite's
    field. The one check of a suite's environments, with adapters built or from the specs alone."""
    check_compatible(suite_path, deployment, assessment)
    try:
        return stored_states(arrays)
    except StoredStateError as exc:
        raise EnvironmentSpecError(str(exc), file=suite_path, field="assessment.start_states") from None
