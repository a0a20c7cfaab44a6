"""J of the uniform-random policy in each MinAtar and Brax suite: the floor the gate thresholds stand on.

    python benchmarks/random_policy.py [--episodes 2000] [--brax-episodes 256]

J is the suite's: discounted by the deployment gamma over the deployment horizon, from mu_D,
by Monte Carlo. Writes benchmarks/results/random-policy.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

from evagate.envs.rollout import deployment_fn  # noqa: E402
from evagate.evaluation.measure import SuiteContext  # noqa: E402
from evagate.nets.policy import uniform_policy_for  # noqa: E402
from evagate.suite import load_suite  # noqa: E402

GAMES = ("breakout", "asterix", "freeway", "spaceinvaders")
BRAX = ("reacher", "ant", "halfcheetah")


def random_policy_j(suite: str, episodes: int) -> tuple[float, float]:
    """(J, its standard error) of the uniform-random policy (uniform on [-1, 1]^A for Brax)."""
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{suite}.yaml"))
    d = ctx.loaded.suite.deployment
    env = ctx.deployment
    fn = deployment_fn(env, uniform_policy_for(env.action_space), d.horizon, d.gamma, episodes)
    returns = np.asarray(fn({}, env.with_time_limit(env.default_params(), d.horizon), jax.random.PRNGKey(0))[1])
    return float(returns.mean()), float(returns.std(ddof=1) / np.sqrt(len(returns)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--brax-episodes", type=int, default=256, help="episodes per Brax suite (1000 steps each)")
    args = parser.parse_args()
    lines = [
        "# The uniform-random policy's J in each MinAtar suite",
        "",
        f"Command: `python benchmarks/random_policy.py --episodes {args.episodes} "
        f"--brax-episodes {args.brax_episodes}`. J: the suite's deployment",
        "return (gamma 0.99, horizon 200, from mu_D), mean ± standard error. The suites' gate thresholds are",
        "twice this J (rounded), a policy clearly better than acting at random.",
        "",
        "| suite | J of the uniform-random policy | 2 x J |",
        "| --- | ---: | ---: |",
    ]
    for game in GAMES:
        j, se = random_policy_j(game, args.episodes)
        lines.append(f"| {game} | {j:.3f} ± {se:.3f} | {2 * j:.3f} |")
        print(lines[-1], flush=True)
    lines += [
        "",
        "Brax suites (gamma 0.99, horizon 1000; actions uniform on [-1, 1]^A): their thresholds are in the suites.",
        "",
        "| suite | J of the uniform-random policy |",
        "| --- | ---: |",
    ]
    for env in BRAX:
        j, se = random_policy_j(env, args.brax_episodes)
        lines.append(f"| {env} | {j:.3f} ± {se:.3f} |")
        print(lines[-1], flush=True)
    write_text(RESULTS / "random-policy.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
