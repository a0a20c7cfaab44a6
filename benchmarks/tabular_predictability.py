"""Figs. 6 and 7 of the paper, exactly: soft EvA-RL on random 5-state, 2-action MDPs.

    python benchmarks/tabular_predictability.py            # the paper's 1000 trials
    python benchmarks/tabular_predictability.py --quick    # 100 trials, seconds (runs/ only)

Setting (appendix A, Fig. 6): 5 states, 2 actions, gamma 0.9, uniform start distribution, the
assessment start-states s_0 and s_2, the linear predictor of Eq. 9 with a fixed similarity
f(s, s') = phi(s)^T phi(s'). Each trial samples transitions (Dirichlet(1) rows) and rewards
(uniform in [-1, 1]); for each beta a softmax policy is trained by exact gradient ascent on Eq. 13
(Adam, 2000 steps, from uniform logits). Reported per beta, mean ± standard error over trials:
zeta^2 (Fig. 6b), J (Fig. 6c), (J - J_hat)^2 beside zeta^2 (Fig. 7); whether Lemma 3.2,
(J - J_hat)^2 <= zeta^2, held on every trial; and how often the appendix-A.3 number bounds J.

Fig. 6a's similarity values are not in the paper's text; phi below is this benchmark's choice
(positive, so every f > 0), fixed across trials as the paper's is.

Writes benchmarks/results/tabular-predictability.md and .png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

from evagate.paper.soft_predictability import (  # noqa: E402
    policy_quality,
    predictability_quadratic,
    predictor_matrix,
    relaxed_upper_bound,
    soft_predictability_policy,
)

STATES, ACTIONS, GAMMA = 5, 2, 0.9
ASSESSMENT_STATES = (0, 2)
PHI = jnp.asarray([[1.0, 0.1], [0.7, 0.4], [0.1, 1.0], [0.5, 0.6], [0.3, 0.9]])
BETAS = (0.0, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0)
TRIALS, STEPS = 1000, 2000  # the paper's settings, whose results are committed


def run_trials(trials: int, betas: tuple[float, ...], steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Every quantity `[trials, betas]`."""
    mu = jnp.full(STATES, 1.0 / STATES)
    m = predictor_matrix(PHI, ASSESSMENT_STATES)
    q = predictability_quadratic(m, mu)

    def trial(key):
        p_key, r_key = jax.random.split(key)
        transitions = jax.random.dirichlet(p_key, jnp.ones(STATES), (STATES, ACTIONS))
        rewards = jax.random.uniform(r_key, (STATES, ACTIONS), minval=-1.0, maxval=1.0)

        def for_beta(beta):
            logits = soft_predictability_policy(transitions, rewards, mu, GAMMA, m, beta, steps=steps)
            quality = policy_quality(transitions, rewards, mu, GAMMA, m, jax.nn.softmax(logits))
            bound = relaxed_upper_bound(q, mu, jnp.sqrt(quality.zeta_squared))
            return {"j": quality.j, "j_hat": quality.j_hat, "zeta_squared": quality.zeta_squared, "a3_bound": bound}

        return jax.vmap(for_beta)(jnp.asarray(betas))

    out = jax.jit(jax.vmap(trial))(jax.random.split(jax.random.PRNGKey(seed), trials))
    return {name: np.asarray(value, np.float64) for name, value in out.items()}


def _monotone_fraction(values: np.ndarray) -> float:
    """Fraction of trials `[trials, betas]` whose curve never rises as beta grows."""
    tolerance = 1e-4 * np.maximum(np.abs(values).max(axis=1, keepdims=True), 1e-3)
    return float(np.mean(np.all(np.diff(values, axis=1) <= tolerance, axis=1)))


def summarize(results: dict[str, np.ndarray], betas: tuple[float, ...]) -> dict:
    n = results["j"].shape[0]
    squared_gap = (results["j"] - results["j_hat"]) ** 2
    mean = lambda x: x.mean(axis=0)
    se = lambda x: x.std(axis=0, ddof=1) / np.sqrt(n)
    violations = int(np.sum(squared_gap > results["zeta_squared"] + 1e-9))
    return {
        "trials": n,
        "zeta_squared": (mean(results["zeta_squared"]), se(results["zeta_squared"])),
        "j": (mean(results["j"]), se(results["j"])),
        "squared_gap": (mean(squared_gap), se(squared_gap)),
        "lemma_violations": violations,
        "a3_holds": np.mean(results["j"] <= results["a3_bound"] + 1e-9, axis=0),
        "zeta_monotone": bool(np.all(np.diff(mean(results["zeta_squared"])) <= 1e-12)),
        "j_monotone": bool(np.all(np.diff(mean(results["j"])) <= 1e-12)),
        # per trial: the fraction whose own curves never rise as beta grows
        # (a rise counts when it exceeds float32 optimisation noise: 1e-4 of the quantity's scale)
        "trial_zeta_monotone": _monotone_fraction(results["zeta_squared"]),
        "trial_j_monotone": _monotone_fraction(results["j"]),
    }


def plot(summary: dict, betas: tuple[float, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(betas))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, title in ((axes[0], "zeta_squared", "zeta^2 (Fig. 6b)"), (axes[1], "j", "J (Fig. 6c)")):
        m, s = summary[key]
        ax.errorbar(x, m, yerr=s, marker="o", capsize=3)
        ax.set_title(title)
    for key, label in (("zeta_squared", "zeta^2"), ("squared_gap", "(J - J_hat)^2")):
        m, s = summary[key]
        axes[2].errorbar(x, m, yerr=s, marker="o", capsize=3, label=label)
    axes[2].set_title("Fig. 7: Lemma 3.2")
    axes[2].legend()
    for ax in axes:
        ax.set_xticks(x, [f"{b:g}" for b in betas])
        ax.set_xlabel("beta")
    fig.suptitle(f"soft EvA-RL, 5-state 2-action MDPs, {summary['trials']} trials (mean ± s.e.)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=110)
    plt.close(fig)
    temporary.replace(path)


def report(summary: dict, betas: tuple[float, ...], command: str) -> str:
    rows = []
    for i, beta in enumerate(betas):
        z, zs = summary["zeta_squared"][0][i], summary["zeta_squared"][1][i]
        j, js = summary["j"][0][i], summary["j"][1][i]
        g, gs = summary["squared_gap"][0][i], summary["squared_gap"][1][i]
        rows.append(
            f"| {beta:g} | {z:.5f} ± {zs:.5f} | {j:.4f} ± {js:.4f} | {g:.6f} ± {gs:.6f} | "
            f"{summary['a3_holds'][i]:.2f} |"
        )
    return "\n".join(
        [
            "# Soft EvA-RL on tabular MDPs: the paper's Figs. 6 and 7",
            "",
            f"Command: `{command}`. Setting in the script's docstring (5 states, 2 actions, gamma 0.9, uniform mu,",
            "assessment states s_0 and s_2, a fixed similarity; exact gradient ascent on Eq. 13).",
            "",
            "| beta | zeta^2 | J | (J - J_hat)^2 | A.3 number >= J (fraction of trials) |",
            "| ---: | ---: | ---: | ---: | ---: |",
            *rows,
            "",
            f"- Lemma 3.2, (J - J_hat)^2 <= zeta^2: violated on {summary['lemma_violations']} of "
            f"{summary['trials'] * len(betas)} (trial, beta) pairs.",
            f"- Mean zeta^2 non-increasing in beta: {summary['zeta_monotone']}; mean J non-increasing: "
            f"{summary['j_monotone']} (Proposition 3.1).",
            f"- Per trial, curves that never rise as beta grows: zeta^2 {summary['trial_zeta_monotone']:.1%}, "
            f"J {summary['trial_j_monotone']:.1%} (gradient ascent on a non-convex objective may stop at a",
            "  different local optimum for a neighbouring beta, so single trials can break the trend).",
            "- Appendix A.3's epsilon sqrt(mu^T Q^+ mu) (with epsilon = zeta) is not an upper bound in general:",
            "  Q's null space holds the constant value vectors (M 1 = 1) and mu^T 1 = 1, so the Bellman-relaxed",
            "  problem is unbounded; the last column is how often the number still lies above J.",
            "",
            "![Figs. 6 and 7](tabular-predictability.png)",
            "",
        ]
    )


def at_least(lowest: int):
    """An argparse type: an integer of at least `lowest`."""

    def parse(text: str) -> int:
        value = int(text)
        if value < lowest:
            raise argparse.ArgumentTypeError(f"{value} is below {lowest}")
        return value

    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=at_least(2), default=TRIALS, help="random MDPs (a standard error needs 2)")
    parser.add_argument("--steps", type=at_least(1), default=STEPS, help="Adam steps per trial and beta")
    parser.add_argument("--quick", action="store_true", help="100 trials, written under runs/ only")
    args = parser.parse_args()
    trials = 100 if args.quick else args.trials
    command = "python benchmarks/tabular_predictability.py" + (
        " --quick" if args.quick else f" --trials {trials} --steps {args.steps}"
    )
    # Only the paper's settings replace the committed results; any other run is written apart.
    paper = not args.quick and (trials, args.steps) == (TRIALS, STEPS)
    folder = RESULTS if paper else ROOT / "runs" / "benchmarks" / "tabular-predictability"
    name = "tabular-predictability" if paper else f"tabular-predictability-trials{trials}-steps{args.steps}"
    summary = summarize(run_trials(trials, BETAS, args.steps), BETAS)
    plot(summary, BETAS, folder / f"{name}.png")
    text = report(summary, BETAS, command)
    write_text(folder / f"{name}.md", text)
    print(text)
    print(f"wrote {folder / name}.md and .png")


if __name__ == "__main__":
    main()
