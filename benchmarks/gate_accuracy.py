"""What the shipped gates do with held-out candidates: coverage, false accepts, false rejects,
rank correlation and interval width, per environment, on the test split of each environment's zoo.

    python benchmarks/gate_accuracy.py [--games breakout asterix ... ant halfcheetah cartpole cartpole-real] [--dr] [--fresh 20]

Per environment ENV (MinAtar games, Brax reacher, ant and halfcheetah, gymnax CartPole; bundles in
`policies/FOLDER/`, FOLDER from `ENVS`), from `runs/zoo/ENV.zoo` (`evagate zoo build`; the commands are in
the report):
- the zoo gate (`policies/FOLDER/ENV-gate.ckpt` where shipped, else made the same way): the
  neighbours predictor on assessment returns and action-fingerprint statistics fitted on the zoo's
  fit split (`evagate fit --zoo`), calibrated on its calibration split (`evagate calibrate --zoo`),
  on the paper's suite `suites/ENV.yaml`; and the designed suite's (`suites/ENV-designed.yaml`,
  `ENV-designed-gate.ckpt`) where shipped;
- beside it, the shipped EvA-RL pair predictor (`policies/FOLDER/ENV-eva.ckpt`, its own in-run
  calibration, accepted here only to measure it) on the same suite, where the pair is tied to it;
- optionally (`--dr`), the OPE yardstick: DR with a percentile bootstrap over FQE refits, on episodes
  logged by the shipped A2C policy mixed with 10% uniform actions, for a fixed pseudo-random subset of
  the test candidates (`--dr-candidates`), with every gate's metrics on the same subset beside it.
Truth: each candidate's Monte Carlo J from the zoo (states x R episodes: 1024), or where the zoo's has
fewer (128 on Ant and HalfCheetah), `--truth-episodes` (1024) measured again on a seed of the candidate's
own. Every candidate is gated with its own seed. Thresholds: the suite's, and 90% of the
release's J (10% of |J| below the shipped EvA-RL pair's, or the A2C policy's where there is no pair,
by 1024 Monte Carlo episodes). Also:
`--fresh` freshly initialised policies (seeds used nowhere else) and the uniform policy against
every shipped gate of the environment. `cartpole-real`: CartPole's sim-to-real gate, judged against
each candidate's J on the real system (`run_sim_to_real`).

Results are cached per candidate under runs/benchmarks/gate-accuracy/ (the same command resumes);
writes benchmarks/results/gate-accuracy.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, cached_json, write_json, write_text  # noqa: E402

RUNS = ROOT / "runs" / "benchmarks" / "gate-accuracy"
ZOOS = ROOT / "runs" / "zoo"
# Environment -> the folder of its shipped bundles (policies/FOLDER/ENV-eva.ckpt, ENV-gate.ckpt, ...).
ENVS = {
    "breakout": "minatar",
    "asterix": "minatar",
    "freeway": "minatar",
    "spaceinvaders": "minatar",
    "reacher": "brax",
    "ant": "brax",
    "halfcheetah": "brax",
    "cartpole": "cartpole",
}
GAMES = (*ENVS, "cartpole-real")  # cartpole-real: CartPole's sim-to-real gate (run_sim_to_real)
# Test candidates' re-measured truth (`--truth-episodes`) uses TRUTH_SEED + index: above every other seed here
# (gates 1000+, DR 2000+, fresh 3000+, sim-to-real 5000+, the release's at most 50,000).
TRUTH_SEED = 60_000
FRESH_SEED = 31_000_000  # fresh initialisations' seeds start here: no other seed in the repository is this large


def gate_row(candidate, predictor, ctx, seed: int) -> dict:
    from evagate.gate.assess import assess

    report = assess(candidate, predictor, ctx, seed=seed)
    est = report.estimate
    return {
        "j_hat": est.j_hat,
        "lemma": [est.lemma.lower, est.lemma.upper],
        "conformal": [est.conformal.lower, est.conformal.upper],
        "verdict": report.verdict,
        "in_distribution": report.in_distribution.ok,
        "p_value": report.in_distribution.p_value,
        "failed": [c.name for c in report.criteria if not c.passed],
    }


def judge(gate, ctx) -> str:
    """What a cached gate row depends on besides its candidate: the gate's content and the suite
    file that configures it (its rule, interval, confidence and novelty level)."""
    return f"{gate.sha256} {ctx.loaded.sha256}"


def cached_row(path: Path, member) -> dict:
    """The row cached at `path` for the zoo member, or a new one where the zoo was rebuilt (nothing
    cached holds for another candidate)."""
    row = json.loads(path.read_text()) if path.exists() else {}
    return row if row.get("candidate_sha256") == member.sha256 else {"candidate_sha256": member.sha256}


def judge_again(row: dict, gates: dict, candidate, seed: int) -> bool:
    """Judge the candidate again by each gate (key -> (gate, its suite context)) that changed, or
    whose suite changed, since the row was judged: `row[key]` is its `gate_row`. `candidate()`
    loads the bundle, only where a gate is stale. -> whether any was."""
    judged_by = row.get("judged_by")
    if not isinstance(judged_by, dict):  # none, or not one judge per gate: judged again by every gate
        judged_by = row["judged_by"] = {}
    stale = [key for key, (gate, ctx) in gates.items() if judged_by.get(key) != judge(gate, ctx)]
    if stale:
        bundle = candidate()
        for key in stale:
            gate, ctx = gates[key]
            row[key] = gate_row(bundle, gate, ctx, seed)
            judged_by[key] = judge(gate, ctx)
    return bool(stale)


def with_gate(ctx, **gate):
    """The suite with gate settings replaced (its hashes stay the file's)."""

    loaded = ctx.loaded
    new_gate = loaded.suite.gate.model_copy(update=gate)
    return dataclasses.replace(
        ctx, loaded=dataclasses.replace(loaded, suite=loaded.suite.model_copy(update={"gate": new_gate}))
    )


def zoo_predictor(game: str, ctx, zoo: Path) -> Path:
    from evagate.bundle import load_bundle, save_bundle
    from evagate.evaluation.fit import fit_zoo_neighbours
    from evagate.gate.calibrate import refreshed_metadata, zoo_calibration_record
    from evagate.population.manifest import member_record, read_manifest

    shipped = ROOT / "policies" / ENVS[game] / f"{game}-gate.ckpt"
    if shipped.exists():  # the shipped gate, made by the commands in policies/minatar/README.md
        return shipped
    path = RUNS / game / "zoo-predictor.ckpt"
    if path.exists():
        return path
    manifest = read_manifest(zoo)
    names = manifest.names("fit")
    records = [member_record(zoo, manifest, name) for name in names]
    metadata, params = fit_zoo_neighbours(records, [manifest.members[n].group for n in names], ctx, True, zoo.name)
    fitted = load_bundle(save_bundle(RUNS / game / "fitted.ckpt", metadata, predictor_params=params, overwrite=True))
    entries = zoo_calibration_record(fitted, zoo, ctx)
    save_bundle(
        path,
        refreshed_metadata(fitted, entries, ctx, 0, provenance="zoo", source=zoo.name),
        predictor_params=params,
        overwrite=True,
    )
    return path


def release_seed_for(horizon: int) -> int:
    """The seed of the release's 1024-episode truth: 50,000 on MinAtar, 10,000 on Brax's 1000-step episodes."""
    return min(50_000, max(1024, 10_000_000 // horizon))


def truth_of(bundle, ctx, seed: int, episodes: int = 1024) -> tuple[float, float]:
    import jax

    from evagate.evaluation.measure import measure_deployment

    sample = measure_deployment(bundle, ctx, jax.random.PRNGKey(seed), episodes)
    return sample.value, sample.standard_error


def dr_row(candidate, ctx, data, seed: int, resamples: int) -> dict:
    import jax

    from evagate.ope.evaluate import off_policy_estimates, prepare

    started = time.perf_counter()
    intervals, convergence = off_policy_estimates(
        prepare(candidate, ctx, data), ("dr",), jax.random.PRNGKey(seed), ctx.loaded.suite.gate.confidence, 2, resamples
    )
    dr = intervals["dr"]
    return {
        "j_hat": dr.estimate,
        "interval": [dr.low, dr.high],
        "fqe": convergence.model_dump(),
        "seconds": time.perf_counter() - started,
    }


def fresh_bundle(ctx, seed: int, folder: Path):
    import jax

    from evagate.bundle import load_bundle
    from evagate.population.zoo import ZooRecipe, _policy_bundle, policy_of

    path = folder / f"fresh-{seed}.ckpt"
    if path.exists():
        return load_bundle(path)
    policy = policy_of(ctx)
    return _policy_bundle(
        path,
        ctx,
        policy,
        jax.device_get(policy.init(jax.random.PRNGKey(seed))),
        {"kind": "fresh", "seed": seed},
        ZooRecipe(),
    )


def uniform_bundle(ctx, folder: Path):
    from evagate.bundle import load_bundle
    from evagate.nets.policy import uniform_policy_for
    from evagate.population.zoo import ZooRecipe, _policy_bundle

    path = folder / "uniform.ckpt"
    if path.exists():
        return load_bundle(path)
    return _policy_bundle(
        path, ctx, uniform_policy_for(ctx.deployment.action_space), {}, {"kind": "uniform"}, ZooRecipe()
    )


def dr_subset(names: list[str], count: int) -> list[str]:
    """The test candidates that get a DR interval: the first `count` in the order of their names' SHA-256,
    a fixed pseudo-random subset (0: all of them)."""
    ordered = sorted(names, key=lambda name: hashlib.sha256(name.encode()).hexdigest())
    return ordered[:count] if count > 0 else ordered


def good_margin(threshold: float, release_j: float) -> float:
    """How far above the threshold a candidate's J must lie to count in the false-reject rate: 10% of
    |threshold|, or, for a threshold of 0 (which has no scale of its own), 10% of |release J|."""
    return 0.1 * abs(threshold) if threshold != 0 else 0.1 * abs(release_j)


def metrics(
    rows: list[dict], key: str, threshold: float, interval: str, release_j: float, truth_key: str = "j"
) -> dict:
    truth = np.array([r[truth_key] for r in rows])
    j_hat = np.array([r[key]["j_hat"] for r in rows])
    bounds = np.array([r[key][interval] for r in rows], dtype=np.float64)
    lower = bounds[:, 0]
    # The gate at this threshold and interval: the lower end reaches it and the novelty test passes.
    in_distribution = np.array([r[key].get("in_distribution", True) for r in rows])
    passed = (lower >= threshold) & in_distribution
    bad = truth < threshold
    good = truth >= threshold + good_margin(threshold, release_j)
    from scipy.stats import spearmanr

    half = (bounds[:, 1] - bounds[:, 0]) / 2
    return {
        "coverage": float(np.mean((bounds[:, 0] <= truth) & (truth <= bounds[:, 1]))),
        "false_accept": (int(np.sum(passed & bad)), int(np.sum(bad))),
        "false_reject": (int(np.sum(~passed & good)), int(np.sum(good))),
        "spearman": float(spearmanr(j_hat, truth).statistic) if len(rows) > 2 else float("nan"),
        "median_half_width": float(np.median(half)),
        "half_width_share": float(np.median(half) / abs(release_j)),
    }


def run_game(game: str, args) -> dict | None:
    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.population.manifest import read_manifest
    from evagate.suite import load_suite

    zoo = ZOOS / f"{game}.zoo"
    if not (zoo / "zoo.json").exists():
        print(f"{game}: no zoo at {zoo}; skipped", flush=True)
        return None
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    manifest = read_manifest(zoo)
    predictor = load_bundle(zoo_predictor(game, ctx, zoo))
    shipped = ROOT / "policies" / ENVS[game]
    pair = load_bundle(shipped / f"{game}-eva.ckpt")
    if pair.metadata.suite.protocol_sha256 != ctx.loaded.protocol_sha256:
        # CartPole's shipped pair is calibrated for, and tied to, the sim-to-real suite: no pair rows.
        print(f"{game}: the shipped pair is tied to suite '{pair.metadata.suite.name}'; no pair rows", flush=True)
        pair = None
    designed = None
    designed_suite = ROOT / "suites" / f"{game}-designed.yaml"
    designed_gate = shipped / f"{game}-designed-gate.ckpt"
    if designed_suite.exists() and designed_gate.exists():
        designed = (load_bundle(designed_gate), SuiteContext.build(load_suite(designed_suite)))
    pair_ctx = with_gate(ctx, accept_calibration=["in-run"])  # measured, not shipped: in-run certifies nothing
    # The release's J: 1024 Monte Carlo episodes on a seed of its own; the report states its standard error.
    release_seed = release_seed_for(ctx.loaded.suite.deployment.horizon)
    release = pair if pair is not None else load_bundle(shipped / f"{game}-a2c.ckpt")
    release_j, release_se = cached_json(
        RUNS / game / f"release-{release.sha256[:12]}-{ctx.loaded.protocol_sha256[:12]}.json",
        lambda: list(truth_of(release, ctx, release_seed)),
    )
    data = None
    with_dr = args.dr is not None and (not args.dr or game in args.dr)
    if with_dr:
        import jax

        from evagate.ope.collect import log_behaviour

        logger = load_bundle(shipped / f"{game}-a2c.ckpt")
        data = log_behaviour(
            ctx.deployment,
            logger.policy,
            logger.policy_params,
            jax.random.PRNGKey(40_000),
            args.logged,
            ctx.loaded.suite.deployment.horizon,
            0.1,
        )
    rows = []
    names = manifest.names("test")
    dr_names = dr_subset(names, args.dr_candidates)
    row_gates = {"zoo": (predictor, ctx)}
    if pair is not None:
        row_gates["pair"] = (pair, pair_ctx)
    if designed is not None:
        row_gates["designed"] = designed
    for index, name in enumerate(names):
        member = manifest.members[name]
        path = RUNS / game / "rows" / f"{name}.json"
        row = cached_row(path, member)
        row |= {"candidate": name, "j": member.value, "j_se": member.value_se, "episodes": member.episodes}
        if member.episodes < args.truth_episodes:  # a cheaper zoo's truth: measured again, once, on a seed of its own
            if row.get("truth", {}).get("episodes") != args.truth_episodes:
                j, se = truth_of(load_bundle(zoo / member.bundle), ctx, TRUTH_SEED + index, args.truth_episodes)
                row["truth"] = {
                    "j": float(j),
                    "j_se": float(se),
                    "episodes": args.truth_episodes,
                    "seed": TRUTH_SEED + index,
                }
                write_json(path, row, indent=1)
            truth = row["truth"]
            row |= {"zoo_j": member.value, "j": truth["j"], "j_se": truth["j_se"], "episodes": truth["episodes"]}
        if judge_again(row, row_gates, lambda bundle=member.bundle: load_bundle(zoo / bundle), 1000 + index):
            write_json(path, row, indent=1)
        rows.append(row)
        pair_text = f", pair J_hat {row['pair']['j_hat']:.3f}" if pair is not None else ""
        print(
            f"  {game} {name}: J {row['j']:.3f}, zoo J_hat {row['zoo']['j_hat']:.3f} {row['zoo']['verdict']}{pair_text}",
            flush=True,
        )

    for name in dr_names if with_dr else []:  # in the subset's own order, so a partial run is a random sample
        index, row = names.index(name), rows[names.index(name)]
        if "fqe" not in row.get("dr", {}):  # a row without it was fitted by an FQE that stopped early
            candidate = load_bundle(zoo / manifest.members[name].bundle)
            row["dr"] = dr_row(candidate, ctx, data, 2000 + index, args.model_resamples)
            write_json(RUNS / game / "rows" / f"{name}.json", row, indent=1)
            print(f"  {game} {name}: DR {row['dr']['j_hat']:.3f} in {row['dr']['seconds']:.0f} s", flush=True)

    floor = []
    folder = RUNS / game / "floor"
    gates = [("zoo gate", predictor, ctx)] + ([("pair gate", pair, ctx)] if pair is not None else [])
    if designed is not None:
        gates.append(("designed gate", designed[0], designed[1]))
    for i in range(args.fresh):
        candidate = fresh_bundle(ctx, FRESH_SEED + i, folder)
        floor.append(
            {
                "candidate": f"fresh seed {FRESH_SEED + i}",
                **{label: gate_row(candidate, p, c, 3000 + i) for label, p, c in gates},
            }
        )
    candidate = uniform_bundle(ctx, folder)
    floor.append({"candidate": "uniform", **{label: gate_row(candidate, p, c, 3999) for label, p, c in gates}})

    # "90% of the release": 10% of |J| below the release's J (0.9 J for positive returns).
    thresholds = {
        "suite": ctx.loaded.suite.gate.threshold,
        "90% of the release": round(release_j - 0.1 * abs(release_j), 3),
    }
    keys = [("zoo", "lemma-3.2"), ("zoo", "conformal")]
    if pair is not None:
        keys += [("pair", "lemma-3.2"), ("pair", "conformal")]
    if designed is not None:
        keys = [("designed", "lemma-3.2"), ("designed", "conformal")] + keys
    with_dr_rows = [row for row in rows if "fqe" in row.get("dr", {})]  # cached ones count too
    dr_rows = len(with_dr_rows)
    table = {
        bar: {f"{k}:{i}": metrics(rows, k, t, i.replace("lemma-3.2", "lemma"), release_j) for k, i in keys}
        for bar, t in thresholds.items()
    }
    # DR beside every gate on the same candidates: the subset that has a DR interval.
    dr_table = (
        {
            bar: {
                f"{k}:{i}": metrics(with_dr_rows, k, t, i.replace("lemma-3.2", "lemma"), release_j)
                for k, i in [*keys, ("dr", "interval")]
            }
            for bar, t in thresholds.items()
        }
        if dr_rows > 2
        else None
    )
    assessment_steps = ctx.k * ctx.loaded.suite.assessment.rollouts_per_state * ctx.loaded.suite.assessment.horizon
    # The evaluation an assessment replaces is a 1024-episode one, also where a zoo's own truth is
    # smaller (a cheaper zoo must not make the assessment look dearer than it is).
    truth_episodes = int(np.median([r["episodes"] for r in rows])) if rows else 1024
    mc_steps = max(1024, truth_episodes) * ctx.loaded.suite.deployment.horizon
    designed_cost = None
    if designed is not None:
        a = designed[1].loaded.suite.assessment
        designed_cost = designed[1].k * a.rollouts_per_state * a.horizon / mc_steps
    return {
        **_result(game, release_j, release_se, thresholds, table, rows, floor),
        "dr_rows": dr_rows,
        "dr_table": dr_table,
        "dr_candidates": args.dr_candidates,
        "dr_setup": {"logged": args.logged, "model_resamples": args.model_resamples},
        "calibration": len(manifest.names("calibration")),
        "fit": len(manifest.names("fit")),
        "recipe": manifest.recipe,
        "zoo_suite": manifest.suite,
        "cost": assessment_steps / mc_steps,
        "truth_episodes": truth_episodes,
        "zoo_truth_episodes": int(np.median([manifest.members[r["candidate"]].episodes for r in rows])) if rows else 0,
        "folder": ENVS[game],
        "release": f"`policies/{ENVS[game]}/{Path(release.path).name}`"
        + (
            " (the shipped EvA-RL pair)"
            if pair is not None
            else " (standard A2C: the shipped pair is tied to the sim-to-real suite)"
        ),
        "designed_cost": designed_cost,
        "predictor_sha": predictor.sha256,
        "designed_sha": designed[0].sha256 if designed is not None else None,
        "zoo_gate_calibration": calibration_size(predictor),
        "designed_calibration": calibration_size(designed[0]) if designed is not None else None,
        "designed_suite": (designed[1].loaded.suite.assessment.model_dump(mode="json") | {"k": designed[1].k})
        if designed is not None
        else None,
    }


def _result(
    game: str, release_j: float, release_se: float, thresholds: dict, table: dict, rows: list, floor: list
) -> dict:
    """The fields every environment's result has (the report reads them)."""
    return {
        "game": game,
        "release_j": release_j,
        "release_se": release_se,
        "thresholds": thresholds,
        "table": table,
        "rows": rows,
        "floor": floor,
        "test": len(rows),
    }


def run_sim_to_real(args) -> dict | None:
    """CartPole's real-system gate: the designed suite's predictor calibrated on gymnasium's CartPole-v1
    (`policies/cartpole/cartpole-real-gate.ckpt`, `suites/cartpole-designed-real.yaml`), on the zoo's
    test split; truth: each candidate's Monte Carlo J on the real system (1024 episodes, host rollouts)."""
    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.population.manifest import read_manifest
    from evagate.suite import load_suite

    zoo = ZOOS / "cartpole-designed.zoo"
    gate_path = ROOT / "policies" / "cartpole" / "cartpole-real-gate.ckpt"
    if not (zoo / "zoo.json").exists() or not gate_path.exists():
        print(f"cartpole sim-to-real: no zoo at {zoo} or no {gate_path.name}; skipped", flush=True)
        return None
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / "cartpole-designed-real.yaml"))
    gate = load_bundle(gate_path)
    manifest = read_manifest(zoo)
    folder = RUNS / "cartpole-real"
    release = load_bundle(ROOT / "policies" / "cartpole" / "cartpole-a2c.ckpt")
    release_j, release_se = cached_json(
        folder / f"release-{release.sha256[:12]}-{ctx.loaded.protocol_sha256[:12]}.json",
        lambda: list(truth_of(release, ctx, 40_000, 4096)),
    )
    rows = []
    for index, name in enumerate(manifest.names("test")):
        member = manifest.members[name]
        path = folder / "rows" / f"{name}.json"
        row = cached_row(path, member)
        cached = json.loads(json.dumps(row))  # a deep copy, to write the row only when it changed
        if "j" not in row:  # the real system's truth, measured once per candidate
            j, se = truth_of(load_bundle(zoo / member.bundle), ctx, 5000 + index)
            row |= {"candidate": name, "j": j, "j_se": se, "episodes": 1024}
        row["j_sim"] = member.value
        judge_again(row, {"real": (gate, ctx)}, lambda bundle=member.bundle: load_bundle(zoo / bundle), 1000 + index)
        if row != cached:
            write_json(path, row, indent=1)
        rows.append(row)
        print(
            f"  cartpole-real {name}: J {rows[-1]['j']:.3f}, J_hat {rows[-1]['real']['j_hat']:.3f} "
            f"{rows[-1]['real']['verdict']}",
            flush=True,
        )
    floor = []
    sim_ctx = SuiteContext.build(load_suite(ROOT / "suites" / "cartpole.yaml"))
    for i in range(args.fresh):
        candidate = fresh_bundle(sim_ctx, FRESH_SEED + i, RUNS / "cartpole" / "floor")
        floor.append(
            {"candidate": f"fresh seed {FRESH_SEED + i}", "real gate": gate_row(candidate, gate, ctx, 3000 + i)}
        )
    floor.append(
        {
            "candidate": "uniform",
            "real gate": gate_row(uniform_bundle(sim_ctx, RUNS / "cartpole" / "floor"), gate, ctx, 3999),
        }
    )
    thresholds = {
        "suite": ctx.loaded.suite.gate.threshold,
        "90% of the release": round(release_j - 0.1 * abs(release_j), 3),
    }
    table = {
        bar: {
            f"real:{i}": metrics(rows, "real", t, i.replace("lemma-3.2", "lemma"), release_j)
            for i in ("lemma-3.2", "conformal")
        }
        for bar, t in thresholds.items()
    }
    sim = np.array([r["j_sim"] for r in rows])
    real = np.array([r["j"] for r in rows])
    a = ctx.loaded.suite.assessment
    return {
        **_result("cartpole-real", release_j, release_se, thresholds, table, rows, floor),
        "calibration": calibration_size(gate),
        "fit": len(manifest.names("fit")),
        "cost": ctx.k * a.rollouts_per_state * a.horizon / (1024 * ctx.loaded.suite.deployment.horizon),
        "predictor_sha": gate.sha256,
        "sim_real_gap": float(np.mean(real - sim)),
        "sim_real_gap_max": float(np.max(np.abs(real - sim))),
    }


def _metrics_table(res: dict, table: dict | None = None) -> list[str]:
    lines = [
        "| threshold | gate | coverage | false accepts | false rejects | Spearman | median half-width | / release J |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for bar, cells in (table or res["table"]).items():
        for key, m in cells.items():
            lines.append(
                f"| {bar} ({res['thresholds'][bar]:g}) | {NAMES[key]} | {m['coverage']:.2f} | "
                f"{_rate(m['false_accept'])} | {_rate(m['false_reject'])} | {m['spearman']:.2f} | "
                f"{m['median_half_width']:.3g} | {m['half_width_share']:.2f} |"
            )
    return lines


def write_sim_to_real(res: dict, command: str) -> list[str]:
    lines = [
        "## cartpole, sim-to-real",
        "",
        f"Command: `{command}`",
        "",
        "Suite `suites/cartpole-designed-real.yaml`: assessed in the gymnax simulator from the designed suite's "
        "start states, deployed on gymnasium's CartPole-v1. Gate `policies/cartpole/cartpole-real-gate.ckpt` "
        f"(content sha256 `{res['predictor_sha'][:12]}`): the designed gate's predictor, calibrated on the real "
        f"system with the CartPole zoo's {res['calibration']} calibration members "
        "(`evagate calibrate --transfer-from suites/cartpole-designed.yaml`). Candidates: the zoo's "
        f"{res['test']} test members; truth: 1024 real-system episodes each. Real minus simulated J over the "
        f"candidates: mean {res['sim_real_gap']:.3f}, largest |gap| {res['sim_real_gap_max']:.3f}.",
        "",
        f"Release `policies/cartpole/cartpole-a2c.ckpt` on the real system: J = {res['release_j']:.3f} ± "
        f"{res['release_se']:.3f}; assessment cost {res['cost']:.2%} of a Monte Carlo evaluation's steps.",
        "",
        *_metrics_table(res),
    ]
    refused = sum(not r["real"]["in_distribution"] for r in res["rows"])
    failed = sum(r["real gate"]["verdict"] == "FAIL" for r in res["floor"])
    lines += [
        "",
        f"Novelty-test refusals among the test candidates: {refused}/{len(res['rows'])}.",
        "",
        f"Floor: {len(res['floor'])} policies (fresh initialisations and the uniform policy); FAIL: real gate "
        f"{failed}/{len(res['floor'])}",
        "",
        "| floor policy | real gate | failed on |",
        "| --- | --- | --- |",
    ]
    for r in res["floor"]:
        g = r["real gate"]
        lines.append(f"| {r['candidate']} | {g['verdict']} (J_hat {g['j_hat']:.3f}) | {', '.join(g['failed'])} |")
    lines += [
        "",
        "| candidate | J (real) | J (simulator) | J_hat | conformal interval | verdict |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in res["rows"]:
        z = r["real"]
        lines.append(
            f"| {r['candidate']} | {r['j']:.3f} ± {r['j_se']:.3f} | {r['j_sim']:.3f} | {z['j_hat']:.3f} | "
            f"[{z['conformal'][0]:.3f}, {z['conformal'][1]:.3f}] | {z['verdict']} |"
        )
    return lines + [""]


NAMES = {
    "real:lemma-3.2": "real-system gate, lemma-3.2",
    "real:conformal": "real-system gate, conformal",
    "designed:lemma-3.2": "designed suite + its zoo gate, lemma-3.2",
    "designed:conformal": "designed suite + its zoo gate, conformal",
    "zoo:lemma-3.2": "paper's suite + zoo gate, lemma-3.2",
    "zoo:conformal": "paper's suite + zoo gate, conformal",
    "pair:lemma-3.2": "pair predictor (in-run calibration), lemma-3.2",
    "pair:conformal": "pair predictor (in-run calibration), conformal",
    "dr:interval": "DR + bootstrap",
}


def _rate(pair) -> str:
    bad, total = pair
    return f"{bad / total:.2f} ({bad}/{total})" if total else "- (0/0)"


def calibration_size(bundle) -> int:
    """How many policies the bundle's calibration record holds."""
    return len((bundle.metadata.calibration or {}).get("policies", []))


def calibration_sentence(res: dict) -> str:
    """Where a gate's calibration record holds more than the zoo's calibration split, say so."""
    sizes = [("zoo gate", res["zoo_gate_calibration"]), ("designed gate", res["designed_calibration"])]
    larger = [f"{what} {n}" for what, n in sizes if n is not None and n > res["calibration"]]
    if not larger:
        return ""
    return (
        f" Calibration records: {', '.join(larger)} policies, the zoo's {res['calibration']} calibration members and "
        f"a calibration zoo of other training runs (`evagate calibrate --append`; commands in "
        f"`policies/{res['folder']}/README.md`)."
    )


def write_report(results: list[dict], command: str) -> Path:

    lines = [
        "# Gate accuracy on held-out candidates",
        "",
        "Command: under each environment's heading (a run for some environments keeps the others' sections).",
        "",
        "Each environment's zoo was built with `evagate zoo build --suite suites/ENV.yaml --out runs/zoo/ENV.zoo "
        "--runs R --steps N --stages S` (the command and recipe are under each environment). Candidates: the zoo's "
        "test split, whose "
        "training runs neither fitted nor calibrated the zoo gate. Truth: the zoo's Monte Carlo J "
        "(512 states x 2 rollouts, unless a section says otherwise). A gate PASSES a candidate when the "
        "interval's lower end reaches the threshold and the novelty test does not refuse it. False-accept rate: "
        "PASS among J < threshold; "
        "false-reject rate: FAIL among J >= threshold + 10% of |threshold| (of |release J| for a threshold of 0). "
        "Targets: coverage >= 0.95, false accepts "
        "<= 5%, Spearman >= 0.9, median half-width <= 10% of the release J, false rejects <= 20%, "
        "assessment cost <= 2% of the Monte Carlo steps.",
        "",
    ]
    for res in results:
        g = res["game"]
        if g == "cartpole-real":
            lines += write_sim_to_real(res, command)
            continue
        design = ""
        if res.get("designed_suite"):
            d = res["designed_suite"]
            design = (
                f" Designed suite `suites/{g}-designed.yaml`: k {d['k']}, H_A {d['horizon']}, M "
                f"{d['rollouts_per_state']}"
                + (f", gamma {d['gamma']:g}" if d.get("gamma", 1.0) != 1.0 else "")
                + f" (assessment cost {res['designed_cost']:.2%}); its gate "
                f"`{res['designed_sha'][:12]}`."
            )
        recipe = res["recipe"]
        build = (
            f"evagate zoo build --suite suites/{g}.yaml --out runs/zoo/{g}.zoo --runs {len(recipe['seeds'])} "
            f"--steps {recipe['steps']} --stages {recipe['stages']}"
            + (f" --states {recipe['states']}" if recipe["states"] != 512 else "")
            + (f" --rollouts-per-state {recipe['rollouts_per_state']}" if recipe["rollouts_per_state"] != 2 else "")
        )
        episodes = res["truth_episodes"]
        zoo_episodes = res.get("zoo_truth_episodes", episodes)
        truth = (
            ""
            if episodes >= 1024 and zoo_episodes >= 1024
            else f" Truth: {episodes} Monte Carlo episodes per test candidate, measured again by this benchmark on "
            f"seeds of its own; the zoo's own ({recipe['states']} states x {recipe['rollouts_per_state']} rollouts = "
            f"{zoo_episodes} episodes) fitted and calibrated the gates."
            if episodes >= 1024
            else f" Truth here: {recipe['states']} states x {recipe['rollouts_per_state']} rollouts = {episodes} "
            "Monte Carlo episodes per candidate, fewer than the other sections' 1024; the assessment cost is "
            "still stated against a 1024-episode evaluation."
        )
        lines += [
            f"## {g}",
            "",
            f"Command: `{command}`",
            "",
            f"Zoo: `{build}`. Shipped bundles: `policies/{res['folder']}/`.{truth}",
            "",
            f"Zoo gate predictor on the paper's suite: content sha256 `{res['predictor_sha'][:12]}`.{design}",
            "",
            f"Release {res['release']}: J = {res['release_j']:.3f} ± {res['release_se']:.3f}; zoo: "
            f"{res['fit']} fit, {res['calibration']} calibration, {res['test']} test members; assessment cost "
            f"{res['cost']:.2%} of a Monte Carlo evaluation's steps.{calibration_sentence(res)}",
            "",
            *_metrics_table(res),
        ]
        if res.get("dr_table"):
            dr_rows = [r for r in res["rows"] if "fqe" in r.get("dr", {})]
            wanted = min(res["dr_candidates"], res["test"]) if res.get("dr_candidates") else res["test"]
            progress = "" if res["dr_rows"] >= wanted else f" ({wanted} planned; the command resumes)"
            lines += [
                "",
                f"Beside DR + bootstrap, on the {res['dr_rows']} of {res['test']} test candidates that have a DR "
                f"interval{progress}: a fixed pseudo-random subset (the first by SHA-256 of their names). FQE is a "
                "time-aware 2 x 64 ReLU Q-network, 20 Adam steps per Bellman backup, at least max(T, 100) backups "
                f"and until J moved by at most 0.1%: {sum(r['dr']['fqe']['converged'] for r in dr_rows)} of "
                f"{len(dr_rows)} point fits converged. It is fitted on {res['dr_setup']['logged']} episodes logged "
                "by the A2C policy mixed with 10% uniform actions and refitted on "
                f"{res['dr_setup']['model_resamples']} bootstrap resamples; the interval is their percentile "
                "interval.",
                "",
                *_metrics_table(res, res["dr_table"]),
            ]
        refusals = [
            f"{name} gate {sum(not r[name]['in_distribution'] for r in res['rows'])}/{len(res['rows'])}"
            for name in ("designed", "zoo", "pair")
            if res["rows"] and name in res["rows"][0]
        ]
        lines += [
            "",
            "Novelty-test refusals among the test candidates (held-out training runs, so not exchangeable "
            "member by member with the calibration split; the test's level is 0.05): " + ", ".join(refusals) + ".",
        ]
        labels = [label for label in ("designed gate", "zoo gate", "pair gate") if label in res["floor"][0]]
        verdicts = {label: sum(r[label]["verdict"] == "FAIL" for r in res["floor"]) for label in labels}
        lines += [
            "",
            f"Floor: {len(res['floor'])} policies (fresh initialisations and the uniform policy); FAIL: "
            + ", ".join(f"{label} {n}/{len(res['floor'])}" for label, n in verdicts.items()),
            "",
            "| floor policy | " + " | ".join(f"{label} | failed on" for label in labels) + " |",
            "| --- |" + " --- | --- |" * len(labels),
        ]
        for r in res["floor"]:
            lines.append(
                f"| {r['candidate']} | "
                + " | ".join(
                    f"{r[label]['verdict']} (J_hat {r[label]['j_hat']:.3f}) | {', '.join(r[label]['failed'])}"
                    for label in labels
                )
                + " |"
            )
        main = "designed" if res.get("designed_suite") else "zoo"
        lines += [
            "",
            f"Per candidate ({main} gate; pair J_hat beside it):",
            "",
            "| candidate | J | J_hat | conformal interval | verdict | pair J_hat |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in res["rows"]:
            z = r[main]
            lines.append(
                f"| {r['candidate']} | {r['j']:.3f} ± {r['j_se']:.3f} | {z['j_hat']:.3f} | "
                f"[{z['conformal'][0]:.3f}, {z['conformal'][1]:.3f}] | {z['verdict']} | "
                + (f"{r['pair']['j_hat']:.3f} |" if "pair" in r else "- |")
            )
        lines += ["", f"Recipe: `{json.dumps(res['recipe'], sort_keys=True)}`", ""]
    path = RESULTS / "gate-accuracy.md"
    kept = kept_sections(path, {res["game"] for res in results})
    write_text(path, "\n".join(in_game_order(lines + kept)).rstrip("\n") + "\n")
    return path


def section_game(heading: str) -> str:
    """`## cartpole, sim-to-real` -> `cartpole-real`; `## breakout` -> `breakout`."""
    name = heading[3:].strip()
    return {"cartpole, sim-to-real": "cartpole-real"}.get(name, name)


def split_sections(lines: list[str]) -> tuple[list[str], list[list[str]]]:
    """The lines before the first `## ` heading, and each section from its heading to the next."""
    head: list[str] = []
    sections: list[list[str]] = []
    for line in lines:
        if line.startswith("## "):
            sections.append([line])
        elif sections:
            sections[-1].append(line)
        else:
            head.append(line)
    return head, sections


def in_game_order(lines: list[str]) -> list[str]:
    """The report's lines with its `## ENV` sections in GAMES' order (any other section after them),
    so a run that rewrites some sections does not move them."""
    head, sections = split_sections(lines)
    rank = {game: i for i, game in enumerate(GAMES)}
    sections.sort(key=lambda section: rank.get(section_game(section[0]), len(rank)))
    for section in sections:  # a blank line before every heading, whichever section ended the file
        while section[-1] == "":
            section.pop()
        section.append("")
    return head + [line for section in sections for line in section]


def kept_sections(path: Path, rerun: set[str]) -> list[str]:
    """The sections (`## ENV` to the next) of an earlier report for the environments not rerun now,
    each with the command that made it (an older report names one command, in its header)."""
    if not path.exists():
        return []
    old = path.read_text().splitlines()
    header_command = next((line for line in old if line.startswith("Command: `")), None)
    _, sections = split_sections(old)
    kept: list[str] = []
    for section in sections:
        if section_game(section[0]) in rerun:
            continue
        if header_command and not any(line.startswith("Command: `") for line in section):
            section = [section[0], "", header_command, *section[1:]]
        kept += section
    return kept


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=list(GAMES))
    parser.add_argument("--fresh", type=int, default=20)
    parser.add_argument(
        "--dr",
        nargs="*",
        default=None,
        metavar="GAME",
        help="also DR + bootstrap (about a minute per candidate), for every game or the ones named",
    )
    parser.add_argument(
        "--dr-candidates",
        type=int,
        default=24,
        help="DR on this many test candidates per game, a fixed pseudo-random subset (0: every one)",
    )
    parser.add_argument(
        "--truth-episodes",
        type=int,
        default=1024,
        help="test candidates whose zoo truth has fewer Monte Carlo episodes are measured again with this many "
        "(Brax: about 2.5 min each on 2 CPU cores); 0 keeps the zoo's",
    )
    parser.add_argument("--logged", type=int, default=256)
    parser.add_argument("--model-resamples", type=int, default=10)
    args = parser.parse_args()
    results = [res for game in args.games if game != "cartpole-real" and (res := run_game(game, args)) is not None]
    if "cartpole-real" in args.games and (res := run_sim_to_real(args)) is not None:
        results.append(res)
    command = "python benchmarks/gate_accuracy.py " + " ".join(sys.argv[1:])
    print(f"wrote {write_report(results, command.strip())}")


if __name__ == "__main__":
    main()
