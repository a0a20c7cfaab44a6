"""`evagate suite validate` without JAX: a suite's environments and start states checked from the
recorded specs of `static` (gymnax, gridworld, Brax on spring) or, for gymnasium ids, from the
gymnasium adapter, which is host-side and imports no JAX either. Brax on another backend is left to
the caller."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from evagate.envs.static import check_stored_states, check_suite_environments, spaces_of, static_spec
from evagate.errors import EnvironmentSpecError


def _checks(
    env_id: str, field: str, suite_path: str
) -> tuple[dict[str, Any], Callable[[dict[str, np.ndarray]], Any]] | None:
    """(spaces, stored-state check) of one environment, or None when only JAX can tell."""
    spec = static_spec(env_id)
    if spec is not None:
        return spec, lambda arrays: check_stored_states(env_id, arrays)
    if env_id.startswith("gymnasium:"):
        from evagate.envs.registry import make_env

        try:
            env = make_env(env_id)
        except EnvironmentSpecError as exc:
            raise EnvironmentSpecError(exc.message, file=suite_path, field=field) from None
        return spaces_of(env), env.stored_states
    return None


def validate_without_jax(loaded: Any) -> bool:
    """Check a loaded suite's environments and start states. -> False (nothing checked) when an
    environment needs JAX to be described; the caller then builds the suite's context."""
    suite, path = loaded.suite, str(loaded.path)
    deployment = _checks(suite.deployment.env, "deployment.env", path)
    assessment = _checks(suite.assessment_env, "assessment.env", path)
    if deployment is None or assessment is None:
        return False
    check_suite_environments(path, deployment[0], assessment[0], assessment[1], loaded.start_states)
    return True
