"""Writes `specs.json`, the static specs of `evagate.envs.static`, from the live adapters:

    python -m evagate.envs.record_specs

Apart from `static` because it builds the adapters (JAX, gymnax), which `static` must not import.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from evagate.envs.static import SPECS_PATH


def describe(env: Any) -> dict[str, Any]:
    """A live adapter's static spec, as `specs.json` records it."""
    spec: dict[str, Any] = {
        "observation_shape": list(env.observation_shape),
        "action_space": env.action_space.to_json(),
    }
    if hasattr(env, "size"):  # a gridworld
        spec["grid_size"] = env.size
    else:
        import jax

        template = env.state_arrays(
            jax.tree_util.tree_map(lambda s: np.zeros((1, *s.shape), s.dtype), env._template_state)
        )
        spec["state_fields"] = {name: list(value.shape[1:]) for name, value in sorted(template.items())}
    return spec


def live_specs() -> dict[str, Any]:
    from evagate.envs.ids import BRAX_IDS, GRIDWORLD_IDS, GYMNAX_IDS
    from evagate.envs.registry import make_env

    # Brax ids on their default backend (spring); `brax:<name>@<backend>` is checked by building it.
    ids = (
        [f"gridworld:{n}" for n in GRIDWORLD_IDS]
        + [f"gymnax:{n}" for n in GYMNAX_IDS]
        + [f"brax:{n}" for n in BRAX_IDS]
    )
    return {env_id: describe(make_env(env_id)) for env_id in ids}


if __name__ == "__main__":
    SPECS_PATH.write_text(json.dumps(live_specs(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {SPECS_PATH}")
