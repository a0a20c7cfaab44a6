"""MinAtar at the paper's scale: the A2C learning-rate sweep and the EvA-RL grid.

    python benchmarks/minatar.py lr-sweep [--steps 2000000]
    python benchmarks/minatar.py grid [--steps 10000000] [--seeds 3]
    python benchmarks/minatar.py report
    python benchmarks/minatar.py ship        # seed-0 bundles -> policies/minatar/
    python benchmarks/minatar.py reference   # plain A2C on the environments' own episode lengths

Every (game, beta, predictor mode, seed) is a cell with its own run directory under
runs/benchmarks/minatar/ (git-ignored). A cell checkpoints while it trains and writes result.json
when it is evaluated, so the same command, run again after a kill, resumes
the unfinished cell and skips the finished ones. A finished cell's result.json is also copied to
benchmarks/results/minatar-cells/ (committed, a few hundred bytes each), so a fresh checkout skips
the cells already done. After each cell the results file is rewritten from every finished cell:
benchmarks/results/minatar.md (grid) or minatar-lr.md (sweep).

A cell's numbers:
- final return: the mean undiscounted episodic return of the training episodes that ended in the
  last 20 updates (128k steps), as PureJaxRL reports it; episodes are capped at the suite's
  deployment horizon (200 steps).
- full-episode return: the final policy's mean undiscounted return over 64 episodes of the
  environment's own length (1000 steps, Freeway 2500), comparable to the reference numbers.
- predictor MAE: |psi(s_D; Xi_A) - V(s_D)| averaged over 64 start states s_D ~ mu_D, where V(s_D)
  is the near-exhaustive Monte Carlo value of 256 deployment rollouts from that very state and
  Xi_A is a fresh assessment of the final policy from the suite's start states; also J_hat, the
  Monte Carlo J, and steps/s of training.
Grid order: seed 0 of every game and beta, then the frozen-predictor cells (Fig. 2: the beta = 0
run's co-learned predictor, pre-trained on a standard A2C run's policies, kept fixed), then the
other seeds, so that a partial grid is already a complete picture for one seed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, finished_cells, git_commit, mean_se, standard_error, write_text  # noqa: E402

RUNS = ROOT / "runs" / "benchmarks" / "minatar"
CELL_RESULTS = RESULTS / "minatar-cells"  # committed copies of the finished cells' result.json
RESULTS_PREFIX = ""  # "quick-" for a --quick grid, whose cells live apart from the paper-scale ones
GAMES = ("breakout", "asterix", "freeway", "spaceinvaders")
BETAS = (0.0, 0.01, 0.1)
FROZEN_BETAS = (0.01, 0.1)
LAST_UPDATES = 20
QUERY_STATES, MC_ROLLOUTS = 64, 256
FULL_EPISODES = 64
REFERENCE = {  # absolute returns at 10M steps measured on this CPU
    "breakout": (5.5, 23.0),
    "asterix": (9.7, 12.4),
    "spaceinvaders": (142, 166),
    "freeway": (47, 59),
}


def grid_cell(game: str, beta: float, seed: int, mode: str = "co-learn") -> Path:
    return RUNS / f"{game}-beta{beta:g}-{mode}-s{seed}"


def sweep_cell(game: str, lr: float, seed: int = 0) -> Path:
    return RUNS / f"lr-{game}-lr{lr:g}-s{seed}"


def reference_cell(game: str, seed: int = 0, normalized: bool = False, anneal: bool = False) -> Path:
    return RUNS / f"ref-{game}-fullepisodes{'-normadv' if normalized else ''}{'-anneal' if anneal else ''}-s{seed}"


def run_cell(
    out: Path,
    game: str,
    beta: float,
    seed: int,
    steps: int,
    mode: str = "co-learn",
    lr: float | None = None,
    predictor_updates: int | None = None,
    training_horizon: int | None = None,
    normalize_advantages: bool | None = None,
    anneal_lr: bool | None = None,
) -> dict:
    """Train (or resume) one cell, evaluate it, write result.json; return the result."""
    import jax
    import numpy as np

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext, measure_behaviour
    from evagate.suite import load_suite
    from evagate.train.driver import TrainSpec, config_for_suite, run_training

    result_path = out / "result.json"
    done = finished_result(out)
    if done is not None:
        return json.loads(done.read_text())
    suite = ROOT / "suites" / f"{game}.yaml"
    ctx = SuiteContext.build(load_suite(suite))
    overrides = dict(total_timesteps=steps, beta=beta, co_learn=mode == "co-learn")
    if lr is not None:
        overrides["lr"] = lr
    if predictor_updates is not None:
        overrides["predictor_updates"] = predictor_updates
    if training_horizon is not None:  # episodes longer than the suite's deployment horizon
        overrides["deployment_horizon"] = training_horizon
    if normalize_advantages is not None:
        overrides["normalize_advantages"] = normalize_advantages
    if anneal_lr is not None:
        overrides["anneal_lr"] = anneal_lr
    frozen = None
    if mode == "frozen":
        frozen = grid_cell(game, 0.0, 0) / "seed-0.ckpt"
        if not frozen.exists():
            raise SystemExit(f"{frozen} is missing: the beta = 0 cell of seed 0 must finish first")
    spec = TrainSpec(config=config_for_suite(ctx, **overrides), seed=seed, checkpoint_every=50, frozen_predictor=frozen)
    started = time.perf_counter()
    resumed_at = _updates_done(out)
    [bundle_path] = run_training(spec, ctx, out, resume=True)
    elapsed = time.perf_counter() - started
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    tail = rows[-LAST_UPDATES:]
    finished = sum(r["episodes"] for r in tail)
    final_return = sum(r["episodic_return"] * r["episodes"] for r in tail) / max(finished, 1)

    bundle = load_bundle(bundle_path)
    key = jax.random.PRNGKey(10_000 + seed)
    behaviour = measure_behaviour(bundle, ctx, key)
    truth, predicted = monte_carlo_truth(bundle, ctx, behaviour, jax.random.fold_in(key, 1))
    full_episode_return = full_episode_returns(bundle, ctx, jax.random.fold_in(key, 2)).mean()
    result = {
        "game": game,
        "beta": beta,
        "mode": mode,
        "seed": seed,
        "steps": steps,
        "lr": spec.config.lr,
        "final_return": final_return,
        "full_episode_return": float(full_episode_return),
        "predictor_mae": None if bundle.predictor is None else float(np.mean(np.abs(predicted - truth))),
        "j_true": float(truth.mean()),
        "j_hat": None if bundle.predictor is None else float(predicted.mean()),
        "steps_per_s": (spec.config.num_updates - resumed_at) * spec.config.num_envs * spec.config.num_steps / elapsed,
        "bundle": os.path.relpath(bundle_path, ROOT),
        "commit": git_commit(),
    }
    write_text(result_path, json.dumps(result, indent=2) + "\n")
    stored = stored_result(out)
    if stored is not None:
        write_text(stored, json.dumps(result, indent=2) + "\n")
    return result


def stored_result(out: Path) -> Path | None:
    """The committed copy of a paper-scale cell's result (none for a --quick cell)."""
    return CELL_RESULTS / f"{out.name}.json" if out.parent == RUNS and RUNS.name == "minatar" else None


def finished_result(out: Path) -> Path | None:
    """The cell's result file, in its run folder or committed, if the cell has finished."""
    for path in (out / "result.json", stored_result(out)):
        if path is not None and path.exists():
            return path
    return None


def _updates_done(out: Path) -> int:
    metrics = out / "metrics.jsonl"
    if not metrics.exists():
        return 0
    return sum(1 for line in metrics.read_text().splitlines() if line.strip())


def monte_carlo_truth(bundle, ctx, behaviour, key):
    """V(s_D) of 64 start states by 256 rollouts each, and psi(s_D; Xi_A) for the same states."""
    import jax

    reset_key, rollout_key = jax.random.split(key)
    returns, predicted = rollouts_and_predictions(
        bundle, ctx, behaviour, reset_key, rollout_key, QUERY_STATES, MC_ROLLOUTS
    )
    return returns.mean(axis=1), predicted


def rollouts_and_predictions(bundle, ctx, behaviour, reset_key, rollout_key, states: int, rollouts: int):
    """Discounted deployment returns `[states, rollouts]` from `states` start states s_D ~ mu_D, and
    psi(s_D; Xi_A) `[states]` for them (Xi_A: `behaviour`'s assessment returns; NaN without a predictor)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from evagate.envs.rollout import assessment_fn
    from evagate.nets.predictor import predicted_values_fn

    d = ctx.loaded.suite.deployment
    env, params = ctx.deployment, ctx.deployment.default_params()
    _, start_states = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(reset_key, states))
    # Rollouts from a given state are what an assessment is; the deployment horizon makes it V(s_D).
    fn = assessment_fn(env, bundle.policy, d.horizon, d.gamma, rollouts)
    query_obs, returns = fn(bundle.policy_params, env.with_time_limit(params, d.horizon), start_states, rollout_key)
    if bundle.predictor is None:  # a run without predictor data (beta 0, no predictor updates)
        return np.asarray(returns), np.full(states, np.nan)
    xi = jnp.asarray(behaviour.returns.mean(axis=1))
    predicted = predicted_values_fn(bundle.predictor)(
        bundle.predictor_params, jnp.asarray(behaviour.start_obs), xi, jnp.asarray(query_obs)
    )
    return np.asarray(returns), np.asarray(predicted)


def full_episode_returns(bundle, ctx, key):
    """Undiscounted returns of 64 episodes of the environment's own length (1000 steps; Freeway
    2500), not the suite's 200-step deployment horizon: the scale PureJaxRL's numbers are on."""
    import numpy as np

    from evagate.envs.rollout import deployment_fn

    params = ctx.deployment.default_params()
    fn = deployment_fn(ctx.deployment, bundle.policy, int(params.max_steps_in_episode), 1.0, FULL_EPISODES)
    return np.asarray(fn(bundle.policy_params, params, key)[1])


def grid_cells(seeds: int, frozen_seeds: int):
    for game in GAMES:
        for beta in BETAS:
            yield game, beta, 0, "co-learn"
    for game in GAMES:
        for beta in FROZEN_BETAS:
            for seed in range(frozen_seeds):
                yield game, beta, seed, "frozen"
    for seed in range(1, seeds):
        for game in GAMES:
            for beta in BETAS:
                yield game, beta, seed, "co-learn"


def read_results(prefix: str = "") -> list[dict]:
    """Every finished cell whose name starts with `prefix`: the run folder's and the committed copies."""
    return finished_cells(RUNS, f"{prefix}*", CELL_RESULTS if RUNS.name == "minatar" else None)


def write_grid_report(command: str, total: int | None = None) -> Path:
    import numpy as np

    results = [r for game in GAMES for r in read_results(f"{game}-")]  # not the sweep's "lr-" cells
    progress = f"Cells finished: {len(results)} of {total}." if total else f"Cells finished: {len(results)}."
    lines = [
        "# EvA-RL on MinAtar: return and predictor error",
        "",
        f"Command: `{command}` (2-core CPU, no GPU; resumable: the same command continues the grid).",
        "A2C (PureJaxRL defaults, 64 envs x 100 steps, one gradient step per batch), deployment horizon 200,",
        "k = 5 assessment start-states, H_A = 10. Final return: training episodes of the last 20 updates.",
        "Predictor MAE: |psi(s_D; Xi_A) - V(s_D)| over 64 start states, V by 256 Monte Carlo rollouts each.",
        "Normalized return: mean return / mean return of beta = 0 (co-learned) for the same game.",
        "Over several seeds a cell shows mean ± standard error.",
        "",
        "Full-episode return: the final policy over 64 episodes of the environment's own length (1000, Freeway 2500).",
        "steps/s: the cell's training steps over its wall time; a cell that shared the CPU with other work or was",
        "paused shows less than its clean speed. The clean speed comparison is `benchmarks/throughput.py`.",
        "The objective is docs/objective.md's (beta on the policy-gradient term's scale).",
        progress,
        "",
        "| game | predictor | beta | seeds | final return (200-step episodes) | normalized | full-episode return "
        "| predictor MAE | J (MC) | J_hat | steps/s |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for game in GAMES:
        base = [r["final_return"] for r in results if r["game"] == game and r["beta"] == 0 and r["mode"] == "co-learn"]
        for mode, betas in (("co-learn", BETAS), ("frozen", FROZEN_BETAS)):
            for beta in betas:
                cell = [r for r in results if r["game"] == game and r["beta"] == beta and r["mode"] == mode]
                if not cell:
                    continue
                returns = [r["final_return"] for r in cell]
                normalized = f"{np.mean(returns) / np.mean(base):.3f}" if base and np.mean(base) != 0 else "-"
                lines.append(
                    f"| {game} | {mode} | {beta:g} | {len(cell)} | {mean_se(returns, digits=2)} | {normalized} | "
                    f"{mean_se([r['full_episode_return'] for r in cell], digits=2)} | "
                    f"{mean_se([r['predictor_mae'] for r in cell], 3)} | {mean_se([r['j_true'] for r in cell], digits=2)} | "
                    f"{mean_se([r['j_hat'] for r in cell], digits=2)} | {np.mean([r['steps_per_s'] for r in cell]):,.0f} |"
                )
    lines += [
        "",
        "Reference at 10M steps (this CPU): PureJaxRL-style A2C / PureJaxRL PPO returns:",
        ", ".join(f"{g} {a} / {p}" for g, (a, p) in REFERENCE.items()) + ".",
        "",
        f"![Fig. 2: normalized return and predictor MAE against beta]({RESULTS_PREFIX}minatar.png)",
        "",
    ]
    path = RESULTS / f"{RESULTS_PREFIX}minatar.md"
    write_text(path, "\n".join(lines))
    plot_grid(results, RESULTS / f"{RESULTS_PREFIX}minatar.png")
    return path


def plot_grid(results: list[dict], path: Path) -> None:
    """The paper's Fig. 2 per game: normalized return and predictor MAE against beta, co-learned
    beside frozen, mean ± standard error over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    games = [g for g in GAMES if any(r["game"] == g for r in results)]
    if not games:
        return
    fig, axes = plt.subplots(2, len(games), figsize=(3.4 * len(games), 5.6), squeeze=False)
    for column, game in enumerate(games):
        base = [r["final_return"] for r in results if r["game"] == game and r["beta"] == 0 and r["mode"] == "co-learn"]
        for mode, betas, style in (("co-learn", BETAS, "o-"), ("frozen", (0.0, *FROZEN_BETAS), "s--")):
            xs, ret, ret_se, mae, mae_se = [], [], [], [], []
            for i, beta in enumerate(betas):
                # beta 0 is standard RL for both panels: the frozen curve starts from the same point
                cell_mode = "co-learn" if beta == 0 else mode
                cell = [r for r in results if r["game"] == game and r["beta"] == beta and r["mode"] == cell_mode]
                if not cell or not base:
                    continue
                values = np.asarray([r["final_return"] for r in cell]) / np.mean(base)
                errors = np.asarray([r["predictor_mae"] for r in cell])
                xs.append(i)
                ret.append(values.mean())
                ret_se.append(standard_error(values))
                mae.append(errors.mean())
                mae_se.append(standard_error(errors))
            if xs:
                axes[0, column].errorbar(xs, ret, yerr=ret_se, fmt=style, capsize=3, label=mode)
                axes[1, column].errorbar(xs, mae, yerr=mae_se, fmt=style, capsize=3, label=mode)
        axes[0, column].set_title(game)
        for row in (0, 1):
            axes[row, column].set_xticks(range(len(BETAS)), [f"{b:g}" for b in BETAS])
        axes[1, column].set_xlabel("beta")
    axes[0, 0].set_ylabel("return / beta = 0 return")
    axes[1, 0].set_ylabel("predictor MAE")
    axes[0, 0].legend()
    seeds = sorted(
        {
            sum(r["game"] == g and r["beta"] == b and r["mode"] == m for r in results)
            for g, b, m in {(r["game"], r["beta"], r["mode"]) for r in results}
        }
    )
    count = str(seeds[0]) if seeds[0] == seeds[-1] else f"{seeds[0]}-{seeds[-1]}"
    fig.suptitle(
        "MinAtar: final return (normalized by the same game's beta = 0 runs) and predictor MAE against beta; "
        f"points: mean, error bars: ± standard error over {count} seeds per cell",
        fontsize=9,
    )
    fig.tight_layout()
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=100)
    plt.close(fig)
    temporary.replace(path)


def write_reference_report(command: str) -> Path:
    """Plain A2C trained on full-length episodes (raw and standardized advantages) beside the
    grid's beta = 0 cell (200-step episodes)."""
    grid = {r["game"]: r for game in GAMES for r in read_results(f"{game}-beta0-co-learn-s0")}

    def full_return(path: Path) -> str:
        path = path / "result.json"
        return f"{json.loads(path.read_text())['full_episode_return']:.2f}" if path.exists() else "-"

    lines = [
        "# A2C on the environments' own episode lengths (the reference setting)",
        "",
        "Commands (2-core CPU): `python benchmarks/minatar.py reference --advantages {raw,standardized}",
        "--lr-schedule {constant,anneal}`; beta = 0, no predictor updates, seed 0, 10M steps, LR 5e-3.",
        "The grid trains on the paper's general trajectory length (200-step episodes, D.1); the reference returns "
        "come from A2C and PPO on full-length episodes (1000",
        "steps, Freeway 2500). Every column is the final policy's return over 64 full-length episodes.",
        "",
        "| game | raw advantages, constant LR | standardized, constant LR | standardized, annealed LR "
        "| 200-step episodes (grid, beta 0) | reference A2C / PPO |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for game in GAMES:
        short = f"{grid[game]['full_episode_return']:.2f}" if game in grid else "-"
        a2c, ppo = REFERENCE[game]
        lines.append(
            f"| {game} | {full_return(reference_cell(game))} | "
            f"{full_return(reference_cell(game, normalized=True))} | "
            f"{full_return(reference_cell(game, normalized=True, anneal=True))} | {short} | {a2c} / {ppo} |"
        )
    path = RESULTS / "minatar-reference.md"
    write_text(path, "\n".join(lines) + "\n")
    return path


def write_lr_report(command: str) -> Path:
    import numpy as np

    results = read_results("lr-")
    lrs = sorted({r["lr"] for r in results})
    lines = [
        "# A2C learning-rate sweep on MinAtar",
        "",
        f"Command: `{command}` (2-core CPU). beta = 0, no predictor updates (plain A2C), one seed.",
        "Run with raw advantages and a constant rate, before A2C took PureJaxRL's standardized advantages",
        "and annealed rate (benchmarks/results/minatar-reference.md); the sweep's cells are from that code.",
        "Final return: training episodes of the last 20 updates. Relative: return / the best LR's, per game.",
        "",
        "| game | " + " | ".join(f"lr {lr:g}" for lr in lrs) + " |",
        "| --- | " + " | ".join("---:" for _ in lrs) + " |",
    ]
    relative = {lr: [] for lr in lrs}
    for game in GAMES:
        row = {r["lr"]: r["final_return"] for r in results if r["game"] == game}
        if not row:
            continue
        best = max(row.values())
        for lr, value in row.items():
            relative[lr].append(value / best if best > 0 else 0.0)
        lines.append(f"| {game} | " + " | ".join(f"{row[lr]:.2f}" if lr in row else "-" for lr in lrs) + " |")
    lines.append(
        "| mean relative | " + " | ".join(f"{np.mean(relative[lr]):.3f}" if relative[lr] else "-" for lr in lrs) + " |"
    )
    lines += [
        "",
        "Choice: **5e-3** (the default). 1e-2 led every game at 2M steps, but at 10M steps (grid command,",
        "Breakout, beta = 0, seed 0) its policy collapsed between updates 1100 and 1200 (about 7.5M",
        "steps): training return 5.5 -> 0.5, entropy 0.72 -> 0.12, and it never recovered (final 0.49,",
        "full-episode 0.45). 5e-3 is within 10% of 1e-2 at 2M steps and is the rate the",
        "reference A2C used. A 10M-step sweep over three seeds would settle it; it costs about 3 CPU-hours here.",
    ]
    path = RESULTS / "minatar-lr.md"
    write_text(path, "\n".join(lines) + "\n")
    return path


_GYMNAX_NAMES = {"breakout": "Breakout", "asterix": "Asterix", "freeway": "Freeway", "spaceinvaders": "SpaceInvaders"}
SHIPPED = (("eva", 0.01), ("a2c", 0.0))  # EvA-RL (beta 0.01, co-learned) and the beta 0 baseline


def ship(games: tuple[str, ...] = GAMES) -> Path:
    """Copy the seed-0 grid bundles into policies/minatar/ and update the pairs' rows of its README
    from result.json (the rest of the README, and the gate bundles beside the pairs, are kept).

    A shipped bundle is the grid cell's bundle byte for byte (a directory copied into a temporary
    sibling, then renamed), so its content hash in the README and in every report is the cell's.
    """
    import re
    import shutil

    from evagate.bundle import load_bundle

    target = ROOT / "policies" / "minatar"
    target.mkdir(parents=True, exist_ok=True)
    pair_names = {f"{game}-{name}.ckpt" for game in GAMES for name, _ in SHIPPED}
    remade = {f"{game}-{name}.ckpt" for game in games for name, _ in SHIPPED}  # the pairs this call may replace
    shipped = {
        f"{game}-{name}.ckpt"
        for game in games
        for name, beta in SHIPPED
        if (grid_cell(game, beta, 0) / "result.json").exists()
    }
    rows = {}
    for game in games:
        for name, beta in SHIPPED:
            cell = grid_cell(game, beta, 0)
            result_path = cell / "result.json"
            if not result_path.exists():
                continue
            result = json.loads(result_path.read_text())
            destination = target / f"{game}-{name}.ckpt"
            ship_bundle(ROOT / result["bundle"], destination)
            sha = load_bundle(destination).sha256  # also checks every array's hash after the copy
            rows[destination.name] = (
                f"| {destination.name} | {beta:g} | {result['final_return']:.2f} | "
                f"{result['full_episode_return']:.2f} | {result['j_true']:.3f} | {result['j_hat']:.3f} | "
                f"{result['predictor_mae']:.3f} | `{sha[:12]}` |"
            )
    for stale in target.glob("*.ckpt"):  # a pair of an earlier grid that this one has not remade
        if stale.name in remade and stale.name not in shipped:
            shutil.rmtree(stale)
    readme = target / "README.md"
    lines = readme.read_text().splitlines()
    row = re.compile(r"^\| (\S+\.ckpt) \|")
    earlier = {m[1]: line for line in lines if (m := row.match(line)) and m[1] in pair_names}
    rows = {**{name: line for name, line in earlier.items() if (target / name).exists()}, **rows}
    kept = [line for line in lines if not ((m := row.match(line)) and m[1] in pair_names)]
    header = next(i for i, line in enumerate(kept) if line.startswith("| bundle | beta |"))
    order = [f"{game}-{name}.ckpt" for game in GAMES for name, _ in SHIPPED]
    kept[header + 2 : header + 2] = [rows[name] for name in order if name in rows]
    write_text(readme, "\n".join(kept) + "\n")
    return readme


def ship_bundle(source: Path, destination: Path) -> None:
    """Copy a bundle directory into place by staging it beside the destination and renaming, so a
    failed copy never leaves a half-written shipped bundle."""
    import shutil

    staging = destination.with_name(f".{destination.name}.tmp")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging)
    if destination.exists():
        shutil.rmtree(destination)
    os.replace(staging, destination)


def buffer_episodes(rows: list[dict], config, beta: float | None = None) -> int:
    """Monte Carlo pairs in the predictor's buffer at the end of a run (beta: one cell of a sweep):
    its last `buffer_pairs` metric, or, for runs logged before that metric, min(episodes, Q) over
    the last m updates whose data were not held out (the buffer exactly, with "end" pairing)."""
    mine = [r for r in rows if beta is None or r["beta"] == beta]
    if "buffer_pairs" in mine[-1]:
        return int(mine[-1]["buffer_pairs"])
    fitted = [r for r in mine if r["update"] % config.calibration_every != config.calibration_every - 1]
    return int(sum(min(r["episodes"], config.episodes_per_policy) for r in fitted[-config.buffer_policies :]))


def _use_quick_layout() -> None:
    """A --quick grid: its own run folder and results files, so it never meets a 10M-step cell."""
    global RUNS, RESULTS_PREFIX, GAMES
    RUNS, RESULTS_PREFIX, GAMES = RUNS.with_name("minatar-quick"), "quick-", ("breakout",)


def main() -> None:
    git_commit()  # the commit of the code this process runs
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sweep = sub.add_parser("lr-sweep")
    sweep.add_argument("--steps", type=int, default=2_000_000)
    sweep.add_argument("--lrs", type=float, nargs="+", default=[2.5e-3, 5e-3, 1e-2])
    grid = sub.add_parser("grid")
    grid.add_argument("--steps", type=int, default=10_000_000)
    grid.add_argument("--seeds", type=int, default=3)
    grid.add_argument("--frozen-seeds", type=int, default=1)
    grid.add_argument("--max-cells", type=int, default=None, help="stop after this many cells (resume later)")
    grid.add_argument(
        "--quick",
        action="store_true",
        help="500k steps, one seed, Breakout only, in runs/benchmarks/minatar-quick/ (minutes)",
    )
    sub.add_parser("report")
    reference = sub.add_parser("reference", help="plain A2C trained on full-length episodes")
    reference.add_argument("--steps", type=int, default=10_000_000)
    reference.add_argument("--games", nargs="+", default=list(GAMES))
    reference.add_argument(
        "--advantages",
        choices=("standardized", "raw"),
        default="standardized",
        help="the policy loss's advantages (standardized: TrainConfig's default)",
    )
    reference.add_argument(
        "--lr-schedule",
        choices=("constant", "anneal"),
        default="constant",
        help="anneal: linear decay to 0 over the run (PureJaxRL's ANNEAL_LR)",
    )
    sub.add_parser("ship", help="copy the seed-0 eva (beta 0.01) and a2c (beta 0) bundles to policies/minatar/")
    args = parser.parse_args()

    if args.command == "lr-sweep":
        command = f"python benchmarks/minatar.py lr-sweep --steps {args.steps} --lrs " + " ".join(
            f"{lr:g}" for lr in args.lrs
        )
        for game in GAMES:
            for lr in args.lrs:
                out = sweep_cell(game, lr)
                result = run_cell(out, game, 0.0, 0, args.steps, lr=lr, predictor_updates=0)
                print(
                    f"{out.name}: return {result['final_return']:.2f} ({result['steps_per_s']:,.0f} steps/s)",
                    flush=True,
                )
                write_lr_report(command)
    elif args.command == "grid":
        command = (
            f"python benchmarks/minatar.py grid --steps {args.steps} --seeds {args.seeds} "
            f"--frozen-seeds {args.frozen_seeds}"
        )
        if args.quick:
            _use_quick_layout()
            args.steps, args.seeds, args.frozen_seeds = 500_000, 1, 1
            command = "python benchmarks/minatar.py grid --quick"
        cells = list(grid_cells(args.seeds, args.frozen_seeds))
        for index, (game, beta, seed, mode) in enumerate(cells):
            if args.max_cells is not None and index >= args.max_cells:
                break
            out = grid_cell(game, beta, seed, mode)
            frozen_source = grid_cell(game, 0.0, 0) / "seed-0.ckpt"
            if mode == "frozen" and finished_result(out) is None and not frozen_source.exists():
                # a fresh checkout has the beta = 0 cell's result but not its bundle
                print(f"{out.name}: skipped, its frozen predictor {frozen_source} is not here", flush=True)
                continue
            result = run_cell(out, game, beta, seed, args.steps, mode=mode)
            print(
                f"{out.name}: return {result['final_return']:.2f}, predictor MAE {result['predictor_mae']:.3f} "
                f"({result['steps_per_s']:,.0f} steps/s)",
                flush=True,
            )
            write_grid_report(command, total=len(cells))
    elif args.command == "reference":
        command = (
            f"python benchmarks/minatar.py reference --steps {args.steps} --advantages {args.advantages} "
            f"--lr-schedule {args.lr_schedule}"
        )
        for game in args.games:
            from evagate.envs.registry import make_env

            env = make_env(f"gymnax:{_GYMNAX_NAMES[game]}-MinAtar")
            length = int(env.default_params().max_steps_in_episode)
            standardized = args.advantages == "standardized"
            anneal = args.lr_schedule == "anneal"
            result = run_cell(
                reference_cell(game, normalized=standardized, anneal=anneal),
                game,
                0.0,
                0,
                args.steps,
                predictor_updates=0,
                training_horizon=length,
                normalize_advantages=standardized,
                anneal_lr=anneal,
            )
            print(
                f"{game}: full-episode return {result['full_episode_return']:.2f} (trained on {length}-step episodes)",
                flush=True,
            )
            write_reference_report(command)
    elif args.command == "ship":
        print(ship())
    else:
        print(
            write_grid_report(
                "python benchmarks/minatar.py grid --steps 10000000 --seeds 3 --frozen-seeds 1",
                total=len(list(grid_cells(3, 1))),
            ),
            write_lr_report("python benchmarks/minatar.py lr-sweep --steps 2000000 --lrs 0.0025 0.005 0.01"),
        )


if __name__ == "__main__":
    main()
