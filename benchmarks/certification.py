"""How far to trust the gate (issue 5): coverage, false-accept and false-reject rates and interval
width over held-out candidate checkpoints on MinAtar, beside a DR + bootstrap gate on the same
candidates.

    python benchmarks/certification.py                 # Breakout and Asterix
    python benchmarks/certification.py --quick         # minutes: fewer policies, episodes and refits

The pool, per game: the seed-0 policies of `benchmarks/minatar.py grid` (beta 0, 0.01, 0.1,
co-learned and frozen predictors), two short EvA-RL runs (training stages: 250k and 1M steps), and
degraded copies of each: the actor's logits scaled by a temperature factor (0.75 ... 0.1: ever
closer to uniform) and Gaussian noise on the actor's weights (0.1 ... 1.0 of each layer's spread),
plus the uniform-random policy. The pool is shuffled with a fixed seed and split three ways:
`--fit` policies to fit a zoo predictor, `--calibration` policies to calibrate both predictors
(`evagate calibrate`), and the rest, the candidates, which are exchangeable with the calibration
policies by construction.

Two predictor gates judge each candidate:
- pair: the game's shipped EvA-RL pair (`policies/minatar/GAME-eva.ckpt`, beta 0.01, seed 0) on the
  paper's suite (H_A 10, M 1); its own policy is not in the pool (degraded copies of it are);
- zoo: a linear predictor (Eq. 51 with intercept, `evagate fit`) fitted on the fit split, on
  `suites/GAME-h30.yaml` (the same start states, H_A 30, M 4).
Each candidate's truth is the Monte Carlo J of `--episodes` deployment rollouts from mu_D; gate
decisions follow `rule: lower-bound` at the suite's confidence (0.95), under both intervals, with the
range check, at two thresholds: the suite's (twice the uniform policy's J), which few candidates
fail, and a strict one, 90% of the shipped pair's own J (a candidate must not fall 10% below the
current release), which splits the pool. The DR + bootstrap gate sees
`--logged` episodes of the game's beta = 0 pair (eps = 0.1 uniform actions: the deployed policy's
logs) and PASSES iff the lower end of DR's percentile-bootstrap interval over `--model-resamples`
FQE refits reaches the threshold.

False-accept rate: PASS among candidates whose J is below the threshold; false-reject rate: FAIL
among those at or above it. Per-candidate rows are cached under runs/benchmarks/certification/ (the
same command resumes). Writes benchmarks/results/certification.md, certification-GAME.png (the
candidates) and certification-GAME-{pair,zoo}-calibration.png (the calibration policies).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import minatar  # noqa: E402  (the grid's cells and paths)

ROOT = minatar.ROOT
RUNS = ROOT / "runs" / "benchmarks" / "certification"
RESULTS = minatar.RESULTS
TEMPERATURES = (0.75, 0.5, 0.35, 0.25, 0.15, 0.1)
NOISE_SCALES = (0.1, 0.3, 0.6, 1.0)
STAGE_STEPS = (250_000, 1_000_000)
ACTOR_LAYERS = ("Dense_0", "Dense_2", "Dense_4")  # ActorCriticMLP builds actor and critic layers in turn
LOGITS_LAYER = "Dense_4"


def degraded_params(params: dict, temperature: float = 1.0, noise: float = 0.0, key=None) -> dict:
    """The actor's logits scaled by `temperature` (0: uniform) and/or Gaussian noise of `noise` times
    each actor layer's own standard deviation on its weights. The critic is left alone."""
    import jax
    import jax.numpy as jnp

    layers = dict(params["params"])
    if noise > 0.0:
        for i, name in enumerate(ACTOR_LAYERS):
            kernel = layers[name]["kernel"]
            scale = noise * float(jnp.std(kernel))
            layers[name] = {**layers[name],
                            "kernel": kernel + scale * jax.random.normal(jax.random.fold_in(key, i), kernel.shape)}
    logits = layers[LOGITS_LAYER]
    layers[LOGITS_LAYER] = {"kernel": logits["kernel"] * temperature, "bias": logits["bias"] * temperature}
    return {"params": layers}


def _save_variant(source, out: Path, params: dict, note: dict) -> Path:
    from evagate.bundle import make_metadata, save_bundle

    meta = source.metadata
    metadata = make_metadata(
        bundle_kind="policy", env=meta.env, observation_shape=tuple(meta.observation_shape),
        action_space=source_action_space(source), policy=source.policy, policy_params=params,
        training={"source": str(source.path), "source_sha256": source.sha256, **note,
                  "command": "python benchmarks/certification.py"})
    return save_bundle(out, metadata, policy_params=params, overwrite=True)


def source_action_space(bundle):
    from evagate.envs.base import ActionSpace

    return ActionSpace.from_json(bundle.metadata.action_space)


def stage_bundles(game: str, ctx, quick: bool) -> list[Path]:
    """Short EvA-RL runs (beta 0.01, seed 100): policies at early training stages."""
    from evagate.training import TrainSpec, config_for_suite, run_training

    bundles = []
    for steps in (STAGE_STEPS[:1] if quick else STAGE_STEPS):
        out = RUNS / game / f"stage-{steps}"
        done = out / "seed-100.ckpt"
        if not done.exists():
            spec = TrainSpec(config=config_for_suite(ctx, total_timesteps=steps, beta=0.01), seed=100,
                             checkpoint_every=50)
            [done] = run_training(spec, ctx, out, resume=True)
        bundles.append(done)
    return bundles


def build_pool(game: str, ctx, gate_pair, quick: bool) -> list[Path]:
    """Every policy of the pool as a bundle path (degraded copies are written once)."""
    import jax

    from evagate.bundle import load_bundle

    # Seed 0 only: the pool (and so the split) stays the same while the grid's other seeds finish.
    sources = [ROOT / r["bundle"] for r in minatar.read_results(f"{game}-") if r["seed"] == 0]
    sources += stage_bundles(game, ctx, quick)
    pool_dir = RUNS / game / "pool"
    pool: list[Path] = []
    for index, path in enumerate(sources):
        source = load_bundle(path)
        label = f"{path.parent.name}"
        if source.sha256 != gate_pair.sha256:
            pool.append(path)
        variants = [("t", t, 0.0) for t in TEMPERATURES] + [("n", 1.0, s) for s in NOISE_SCALES]
        for kind, temperature, noise in variants:
            out = pool_dir / f"{label}-{kind}{temperature if kind == 't' else noise:g}.ckpt"
            if not out.exists():
                params = degraded_params(source.policy_params, temperature, noise, jax.random.PRNGKey(index))
                _save_variant(source, out, params, {"temperature": temperature, "noise": noise})
            pool.append(out)
    uniform = pool_dir / "uniform.ckpt"
    if not uniform.exists():
        _save_variant(gate_pair, uniform, degraded_params(gate_pair.policy_params, 0.0), {"temperature": 0.0})
    pool.append(uniform)
    return pool


def _truth(bundle, ctx, key, episodes: int) -> tuple[float, float]:
    from evagate.measure import measure_deployment

    sample = measure_deployment(bundle, ctx, key, episodes)
    return sample.value, sample.standard_error


def policy_label(path: Path) -> str:
    """Grid and stage bundles are all called seed-N.ckpt: name them by their run directory."""
    name = path.name.removesuffix(".ckpt")
    return f"{path.parent.name}-{name}" if name.startswith("seed-") else name


def predictor_gate(bundle, predictor, ctx, seed: int) -> dict:
    from evagate.assess import assess

    report = assess(bundle, predictor, ctx, seed=seed)
    return {"j_hat": report.estimate.j_hat, "in_distribution": report.in_distribution.ok,
            "lemma": [report.estimate.lemma.lower, report.estimate.lemma.upper],
            "conformal": [report.estimate.conformal.lower, report.estimate.conformal.upper]}


def candidate_row(path: Path, gates: dict, ctx, data, args, index: int) -> dict:
    """Truth, each predictor gate's intervals, and the DR gate for one candidate (cached).
    `gates`: name -> (calibrated predictor, suite context)."""
    cache = RUNS / ctx.loaded.suite.name / "rows" / (
        f"{policy_label(path)}-e{args.episodes}-l{args.logged}-r{args.model_resamples}-c{args.calibration}"
        f"-f{args.fit}-s{args.seed}.json")
    if cache.exists():
        return json.loads(cache.read_text())
    import jax

    from evagate.atomic import write_text_atomic
    from evagate.bundle import load_bundle
    from evagate.ope.evaluate import off_policy_estimates, prepare

    bundle = load_bundle(path)
    key = jax.random.PRNGKey(30_000 + index)
    j, j_se = _truth(bundle, ctx, key, args.episodes)
    started = time.perf_counter()
    [dr] = off_policy_estimates(prepare(bundle, ctx, data), ("dr",), jax.random.fold_in(key, 1),
                                ctx.loaded.suite.gate.confidence, 2, args.model_resamples).values()
    row = {
        "candidate": policy_label(path), "j": j, "j_se": j_se,
        **{name: predictor_gate(bundle, predictor, gate_ctx, index) for name, (predictor, gate_ctx) in gates.items()},
        "dr": dr.estimate, "dr_interval": [dr.low, dr.high], "dr_s": time.perf_counter() - started,
    }
    write_text_atomic(cache, json.dumps(row, indent=2) + "\n")
    return row


def gate_metrics(rows: list[dict], threshold: float, interval_of, passes) -> dict:
    """Coverage, false-accept / false-reject rates (with counts) and median width of one gate."""
    truth = np.array([r["j"] for r in rows])
    intervals = np.array([interval_of(r) for r in rows], dtype=np.float64)
    passed = np.array([passes(r) for r in rows])
    bad = truth < threshold
    return {
        "coverage": float(np.mean((intervals[:, 0] <= truth) & (truth <= intervals[:, 1]))),
        "false_accepts": int((passed & bad).sum()), "bad": int(bad.sum()),
        "false_rejects": int((~passed & ~bad).sum()), "good": int((~bad).sum()),
        "median_width": float(np.median(intervals[:, 1] - intervals[:, 0])),
    }


def _rate(count: int, total: int) -> str:
    return f"{count / total:.2f} ({count}/{total})" if total else "- (0/0)"


def plot_candidates(rows: list[dict], threshold: float, path: Path, title: str) -> None:
    """Per predictor gate, J_hat against the Monte Carlo J of each candidate with its conformal
    interval (red where it misses J; grey points were refused as out of distribution), and DR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), sharex=True, sharey=True)
    for ax, name in zip(axes, (PAIR_GATE, ZOO_GATE)):
        for r in rows:
            gate = r[name]
            lo, hi = gate["conformal"]
            if np.isfinite([lo, hi]).all():
                ax.plot([r["j"], r["j"]], [lo, hi], lw=1, alpha=0.5,
                        color="tab:orange" if lo <= r["j"] <= hi else "tab:red")
            ax.plot([r["j"]], [gate["j_hat"]], "o", ms=3, color="black" if gate["in_distribution"] else "tab:grey")
            ax.plot([r["j"]], [r["dr"]], "x", ms=4, color="tab:purple")
        values = [r["j"] for r in rows]
        lo, hi = min(values + [threshold]), max(values)
        ax.plot([lo, hi], [lo, hi], ":", color="grey", lw=0.8)
        ax.axhline(threshold, ls="--", color="tab:green", lw=0.8)
        ax.axvline(threshold, ls="--", color="tab:green", lw=0.8)
        ax.set(xlabel="J (Monte Carlo)", title=GATE_NAMES[name])
        ax.title.set_fontsize(8)
    axes[0].set_ylabel("estimate")
    axes[0].set_ylim(min(values + [threshold]) - 1.0, max(values) + 1.0)
    for style, colour, label in (("o", "black", "J_hat (in distribution)"), ("o", "tab:grey", "J_hat (refused: out of distribution)"),
                                 ("-", "tab:orange", "conformal interval (red: misses J)"), ("x", "tab:purple", "DR estimate"),
                                 ("--", "tab:green", f"threshold {threshold:g}")):
        axes[1].plot([], [], style, color=colour, ms=3, label=label)
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def calibrated_predictor(predictor, calibration: list[Path], ctx, args, name: str):
    """`predictor` with its calibration refreshed on the calibration split (`evagate calibrate`)."""
    from evagate.bundle import load_bundle, save_bundle
    from evagate.calibrate import calibration_record, refreshed_metadata

    path = RUNS / ctx.loaded.suite.name / f"{name}-c{args.calibration}-e{args.episodes}-s{args.seed}.ckpt"
    if not path.exists():
        entries = calibration_record(predictor, [load_bundle(p) for p in calibration], ctx, args.seed, args.episodes)
        save_bundle(path, refreshed_metadata(predictor, entries, ctx, args.seed), policy_params=predictor.policy_params,
                    predictor_params=predictor.predictor_params, overwrite=True)
    return load_bundle(path)


def zoo_predictor(fit: list[Path], ctx, args):
    """A linear predictor (Eq. 51, with intercept) fitted on the fit split (`evagate fit`)."""
    from evagate.bundle import load_bundle, save_bundle
    from evagate.fit import fit_linear_predictor

    path = RUNS / ctx.loaded.suite.name / f"zoo-f{args.fit}-e{ctx.loaded.suite.deployment.query_states}-s{args.seed}.ckpt"
    if not path.exists():
        metadata, params = fit_linear_predictor([load_bundle(p) for p in fit], ctx, args.seed, intercept=True)
        save_bundle(path, metadata, predictor_params=params, overwrite=True)
    return load_bundle(path)


def draw_calibration(game: str, gates: dict) -> None:
    """`evagate calibrate`'s picture for each gate: its calibration policies' J_hat against J, with
    the intervals they support and the suite's threshold."""
    from evagate.certify import Calibration
    from evagate.report.plot import calibration_plot

    for name, (predictor, ctx) in gates.items():
        calibration = predictor.metadata.calibration
        half_widths = Calibration.from_metadata(calibration).half_widths(ctx.loaded.suite.gate.confidence)
        calibration_plot(calibration["policies"], half_widths, ctx.loaded.suite.gate.threshold,
                         RESULTS / f"certification-{game}-{name}-calibration.png",
                         f"{game}, {name} predictor: {len(calibration['policies'])} calibration policies")


PAIR_GATE, ZOO_GATE = "pair", "zoo"
GATE_NAMES = {
    PAIR_GATE: "co-learned pair predictor, paper's suite (H_A 10, M 1)",
    ZOO_GATE: "zoo-fitted linear predictor, suite -h30 (H_A 30, M 4)",
}


def run_game(game: str, args) -> dict:
    import jax

    from evagate.bundle import load_bundle
    from evagate.measure import SuiteContext
    from evagate.ope.collect import log_behaviour
    from evagate.suite import load_suite

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    long_ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}-h30.yaml"))
    gate = ctx.loaded.suite.gate
    gate_pair = load_bundle(ROOT / "policies" / "minatar" / f"{game}-eva.ckpt")
    pool = build_pool(game, ctx, gate_pair, args.quick)
    order = np.random.default_rng(args.seed).permutation(len(pool))
    fit = [pool[i] for i in order[: args.fit]]
    calibration = [pool[i] for i in order[args.fit: args.fit + args.calibration]]
    candidates = [pool[i] for i in order[args.fit + args.calibration:]]
    print(f"{game}: pool {len(pool)}, fit {len(fit)}, calibration {len(calibration)}, candidates {len(candidates)}",
          flush=True)
    gates = {
        PAIR_GATE: (calibrated_predictor(gate_pair, calibration, ctx, args, "pair"), ctx),
        ZOO_GATE: (calibrated_predictor(zoo_predictor(fit, long_ctx, args), calibration, long_ctx, args, "zoo"),
                   long_ctx),
    }

    draw_calibration(game, gates)
    logger = load_bundle(ROOT / "policies" / "minatar" / f"{game}-a2c.ckpt")
    data = log_behaviour(ctx.deployment, logger.policy, logger.policy_params, jax.random.PRNGKey(40_000),
                         args.logged, ctx.loaded.suite.deployment.horizon, 0.1)
    rows = []
    for index, path in enumerate(candidates):
        row = candidate_row(path, gates, ctx, data, args, index)
        rows.append(row)
        print(f"  {row['candidate']}: J {row['j']:.3f}, pair J_hat {row[PAIR_GATE]['j_hat']:.3f}, "
              f"zoo J_hat {row[ZOO_GATE]['j_hat']:.3f}, DR {row['dr']:.3f}", flush=True)

    # Two release bars: the suite's (twice the uniform policy's J), which few candidates fail, and a
    # strict one, 90% of the current release's J (the shipped pair's), which splits the pool.
    pair_j, _ = _truth(gate_pair, ctx, jax.random.PRNGKey(50_000), args.episodes)
    thresholds = {"suite": gate.threshold, "90% of the release": round(0.9 * pair_j, 3)}
    metrics = {}
    for bar, threshold in thresholds.items():
        for name in (PAIR_GATE, ZOO_GATE):
            for kind in ("lemma", "conformal"):
                metrics[(bar, f"{GATE_NAMES[name]}, {'lemma-3.2' if kind == 'lemma' else kind} interval")] = gate_metrics(
                    rows, threshold, lambda r, n=name, k=kind: r[n][k],
                    lambda r, n=name, k=kind, t=threshold: bool(r[n]["in_distribution"] and r[n][k][0] >= t))
        metrics[(bar, "DR + bootstrap")] = gate_metrics(rows, threshold, lambda r: r["dr_interval"],
                                                        lambda r, t=threshold: bool(r["dr_interval"][0] >= t))
    plot_candidates(rows, gate.threshold, RESULTS / f"certification-{game}.png",
                    f"{game}: {len(rows)} held-out candidates")
    return {"game": game, "thresholds": thresholds, "release_j": pair_j, "confidence": gate.confidence, "pool": len(pool),
            "fit": len(fit), "calibration": len(calibration), "candidates": len(rows), "gates": metrics, "rows": rows,
            "out_of_distribution": {name: int(sum(not r[name]["in_distribution"] for r in rows))
                                    for name in (PAIR_GATE, ZOO_GATE)},
            "dr_seconds": float(np.median([r["dr_s"] for r in rows]))}


def write_report(results: list[dict], command: str, args) -> Path:
    lines = [
        "# Certification: how far to trust the gate (issue 5)",
        "",
        f"Command: `{command}` (2-core CPU, sharing it with the MinAtar grid). Per game: the pool of policies",
        "described in `benchmarks/certification.py` (grid policies, training stages, degraded copies, uniform),",
        f"shuffled (seed {args.seed}) and split into {args.fit} policies to fit the zoo predictor, {args.calibration}",
        "calibration policies (both predictors are calibrated on them with `evagate calibrate`) and the held-out",
        f"candidates. Truth: Monte Carlo J of {args.episodes} deployment episodes. Gates use the suite's confidence",
        f"at two thresholds (the suite's, and 90% of the release pair's own J). DR + bootstrap: {args.logged} logged episodes of the beta = 0 pair (eps 0.1), the",
        f"percentile interval over {args.model_resamples} FQE refits. False-accept rate: PASS among candidates with",
        "J < threshold; false-reject rate: FAIL among the others. Targets: coverage >= confidence, false-accept",
        "<= 1 - confidence, narrower median width than DR + bootstrap.",
        "",
        "| game | threshold | gate | coverage | false-accept rate | false-reject rate | median width |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for result in results:
        for (bar, name), m in result["gates"].items():
            lines.append(f"| {result['game']} | {bar} ({result['thresholds'][bar]:g}) | {name} | {m['coverage']:.2f} | "
                         f"{_rate(m['false_accepts'], m['bad'])} | {_rate(m['false_rejects'], m['good'])} | "
                         f"{m['median_width']:.3g} |")
    pooled = {}
    for result in results:
        for name, m in result["gates"].items():
            acc = pooled.setdefault(name, {"covered": 0.0, "n": 0, "fa": 0, "bad": 0, "fr": 0, "good": 0, "widths": []})
            n = result["candidates"]
            acc["covered"] += m["coverage"] * n
            acc["n"] += n
            acc["fa"] += m["false_accepts"]
            acc["bad"] += m["bad"]
            acc["fr"] += m["false_rejects"]
            acc["good"] += m["good"]
    if len(results) > 1:
        for (bar, name), acc in pooled.items():
            lines.append(f"| all | {bar} | {name} | {acc['covered'] / acc['n']:.2f} | {_rate(acc['fa'], acc['bad'])} | "
                         f"{_rate(acc['fr'], acc['good'])} | - |")
    lines += ["", "| game | release J (the pair's) | confidence | pool | fit | calibration | candidates | "
              "out of distribution (pair, zoo) | median DR time per candidate (s) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        ood = r["out_of_distribution"]
        lines.append(f"| {r['game']} | {r['release_j']:.3f} | {r['confidence']:g} | {r['pool']} | {r['fit']} | "
                     f"{r['calibration']} | {r['candidates']} | {ood[PAIR_GATE]}, {ood[ZOO_GATE]} | {r['dr_seconds']:.1f} |")
    lines += ["", "Per candidate (J ± standard error; J_hat and conformal interval of each predictor, * = refused as out",
              "of distribution; DR and its interval):", "",
              "| game | candidate | J | pair J_hat | pair conformal | zoo J_hat | zoo conformal | DR | DR interval |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def cell(gate: dict) -> tuple[str, str]:
        lo, hi = gate["conformal"]
        return f"{gate['j_hat']:.3f}{'' if gate['in_distribution'] else '*'}", f"[{lo:.3f}, {hi:.3f}]"

    for result in results:
        for r in result["rows"]:
            lines.append(f"| {result['game']} | {r['candidate']} | {r['j']:.3f} ± {r['j_se']:.3f} | "
                         + " | ".join(" | ".join(cell(r[name])) for name in (PAIR_GATE, ZOO_GATE))
                         + f" | {r['dr']:.3f} | [{r['dr_interval'][0]:.3f}, {r['dr_interval'][1]:.3f}] |")
    lines += [""] + [f"![{r['game']}](certification-{r['game']}.png)" for r in results]
    lines += ["", "The calibration policies behind each gate (J_hat against J, the intervals they support, the threshold):", ""]
    lines += [f"![{r['game']} {name}](certification-{r['game']}-{name}-calibration.png)" for r in results
              for name in (PAIR_GATE, ZOO_GATE)] + [""]
    path = RESULTS / ("certification-quick.md" if args.quick else "certification.md")
    minatar._write(path, "\n".join(lines))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=["breakout", "asterix"], choices=minatar.GAMES)
    parser.add_argument("--fit", type=int, default=16, help="pool policies the zoo predictor is fitted on")
    parser.add_argument("--calibration", type=int, default=24, help="pool policies that calibrate the predictors")
    parser.add_argument("--episodes", type=int, default=1024, help="Monte Carlo episodes per policy")
    parser.add_argument("--logged", type=int, default=256, help="logged episodes for DR")
    parser.add_argument("--model-resamples", type=int, default=10, help="FQE refits behind DR's interval")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="minutes: 128 Monte Carlo episodes, 64 logged, "
                                                              "4 FQE refits, one training stage")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.logged, args.model_resamples = 128, 64, 4
    command = "python benchmarks/certification.py" + (" --quick" if args.quick else "")
    results = [run_game(game, args) for game in args.games]
    print(write_report(results, command, args))


if __name__ == "__main__":
    main()
