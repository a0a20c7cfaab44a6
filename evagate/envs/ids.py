"""The environment ids evagate knows (docs/contracts.md, 'Environment ids'), checked without importing any simulator."""

from __future__ import annotations

GYMNAX_IDS = (
    "CartPole-v1",  # the simulator of the sim-to-real example (docs/gymnasium.md)
    "Asterix-MinAtar",
    "Freeway-MinAtar",
    "SpaceInvaders-MinAtar",
    "Breakout-MinAtar",
)
BRAX_IDS = ("halfcheetah", "reacher", "ant")
# `brax:ant` runs on spring; `brax:ant@generalized` names another pipeline (envs/brax_env.py).
BRAX_BACKENDS = ("spring", "generalized", "positional")
GRIDWORLD_IDS = ("deploy-4x4", "assess-2x2")
FAMILIES = ("gymnax", "brax", "gridworld", "gymnasium")


def env_id_problem(env_id: str) -> str | None:
    """Why `env_id` is not a valid id, or None when it is."""
    family, sep, name = env_id.partition(":")
    if not sep or not name:
        return f"'{env_id}' is not of the form family:name (families: {', '.join(FAMILIES)})"
    known = {"gymnax": GYMNAX_IDS, "brax": BRAX_IDS, "gridworld": GRIDWORLD_IDS}
    if family == "gymnasium":
        # gymnasium reads "module:Env-v0" as "import module first": a suite must not name code to run.
        if ":" in name:
            return (
                f"'{env_id}' names a module to import; install a package that registers the environment "
                "and declares it in the evagate.state_hooks entry points instead (evagate's docs/gymnasium.md)"
            )
        return None
    if family == "brax" and "@" in name:
        name, _, backend = name.partition("@")
        if backend == BRAX_BACKENDS[0]:
            return f"'{env_id}': spring is the default backend; write brax:{name} (one spelling per environment)"
        if backend not in BRAX_BACKENDS:
            return f"unknown brax backend '{backend}' in '{env_id}' (known: {', '.join(BRAX_BACKENDS)})"
    if family not in known:
        return f"unknown environment family '{family}' in '{env_id}' (known: {', '.join(FAMILIES)})"
    if name not in known[family]:
        return f"unknown environment '{env_id}' (known {family} ids: {', '.join(known[family])})"
    return None
