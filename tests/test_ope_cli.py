"""`evagate log` and `evagate ope` on the appendix-G.1 gridworld, where every number is known.

Behaviour: safe-train-1 mixed with uniform actions, eps = 0.5 over 4 actions, so the logged
action's probability is 0.5 + 0.125 = 0.625 where it is the policy's and 0.125 where it is not.
The risky policy's J is -10 exactly (one deterministic path into lava), and every logged
trajectory that matches that path has return -10, so the self-normalized estimators give -10
exactly and the unbiased ones cover it.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE, suite_variant

EPISODES = 1000


@pytest.fixture(scope="module")
def logged(tmp_path_factory, runner):
    from evagate.cli import app

    out = tmp_path_factory.mktemp("ope") / "safe-train-1.npz"
    result = runner.invoke(
        app,
        [
            "log",
            str(GRIDWORLD / "safe-train-1.ckpt"),
            "--suite",
            str(GRIDWORLD_SUITE),
            "--out",
            str(out),
            "--episodes",
            str(EPISODES),
            "--epsilon",
            "0.5",
        ],
    )
    assert result.exit_code == 0, result.output
    return out


def test_log_writes_the_documented_format(logged):
    with np.load(logged, allow_pickle=False) as npz:
        data = {key: npz[key] for key in npz.files}
    assert set(data) == {"obs", "actions", "rewards", "behaviour_probs", "lengths", "env", "horizon", "format_version"}
    assert str(data["env"]) == "gridworld:deploy-4x4" and int(data["horizon"]) == 20
    n, t = data["actions"].shape
    assert (n, t) == (EPISODES, 20) and data["obs"].shape == (n, t, 3)
    mask = np.arange(t)[None, :] < data["lengths"][:, None]
    assert data["lengths"].min() >= 1 and data["lengths"].max() <= 20
    np.testing.assert_allclose(np.unique(data["behaviour_probs"][mask]), [0.125, 0.625], rtol=1e-6)
    assert np.all(data["rewards"][~mask] == 0) and np.all(data["obs"][~mask] == 0)  # the padding convention


@pytest.mark.slow
def test_ope_estimates_the_risky_policys_value(cli, logged, tmp_path):
    out = tmp_path / "ope.json"
    result = cli(
        "ope",
        GRIDWORLD / "risky.ckpt",
        "--suite",
        GRIDWORLD_SUITE,
        "--data",
        logged,
        "--estimators",
        "tis,wis,pdis,wpdis,fqe,dr,wdr",
        "--model-resamples",
        "4",
        "--json",
        out,
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    estimates = {row["estimator"]: row for row in report["estimates"]}
    assert list(estimates) == ["tis", "wis", "pdis", "wpdis", "fqe", "dr", "wdr"]  # the order asked for
    for name in ("wis", "wpdis", "wdr"):
        assert estimates[name]["estimate"] == pytest.approx(-10.0, abs=1e-4), name
    for name in ("tis", "pdis"):
        row = estimates[name]
        assert row["low"] <= -10.0 <= row["high"] and row["high"] - row["low"] < 15, (name, row)
    assert estimates["dr"]["estimate"] == pytest.approx(-10.0, abs=0.3)
    assert estimates["fqe"]["estimate"] == pytest.approx(-10.0, abs=0.5), report["fqe"]
    # horizon 20: 100 backups at least (the network's training), and each of the 4 refits is reported
    assert 100 <= report["fqe"]["backups"] <= 200 and report["fqe"]["refits"] == 4
    assert f"FQE: {report['fqe']['backups']} Bellman backups" in result.stdout
    assert 1 <= report["effective_sample_size"] < EPISODES
    # 4 refits make a coarse interval, and the report says so (the ESS warning depends on the data)
    coarse = [w for w in report["warnings"] if "percentile intervals over 4 FQE refits" in w]
    assert coarse and coarse[0].startswith("the FQE, DR, WDR intervals") and "warning: the FQE" in result.stdout
    low_ess = report["effective_sample_size"] < max(10, 0.1 * EPISODES)
    assert low_ess == any("effective sample size" in w for w in report["warnings"])
    assert report["data"]["sha256"] and report["checkpoint"]["sha256"] and report["provenance"]["seed"] == 0


def test_same_seed_same_ope_report(cli, logged, tmp_path):
    reports = []
    for name in ("a.json", "b.json"):
        out = tmp_path / name
        assert (
            cli(
                "ope",
                GRIDWORLD / "risky.ckpt",
                "--suite",
                GRIDWORLD_SUITE,
                "--data",
                logged,
                "--estimators",
                "tis,pdis",
                "--json",
                out,
            ).exit_code
            == 0
        )
        report = json.loads(out.read_text())
        report["provenance"].pop("created")
        reports.append(report)
    assert reports[0] == reports[1]


def rewrite(source, target, **changes):
    with np.load(source, allow_pickle=False) as npz:
        data = {key: npz[key] for key in npz.files}
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value(data[key]) if callable(value) else value
    np.savez(target, **data)
    return target


def zero_first_prob(probs):
    probs = probs.copy()
    probs[0, 0] = 0.0
    return probs


@pytest.mark.parametrize(
    "changes, words",
    [
        (dict(env=np.asarray("gymnax:Breakout-MinAtar")), ["env", "gymnax:Breakout-MinAtar", "gridworld:deploy-4x4"]),
        (dict(behaviour_probs=zero_first_prob), ["behaviour_probs", "(0, 1]"]),
        (dict(horizon=np.asarray(5), lengths=lambda x: np.minimum(x, 5)), ["horizon", "shorter"]),
        (dict(rewards=None), ["rewards", "missing"]),
        (dict(lengths=lambda x: x * 0), ["lengths"]),
        (dict(format_version=np.asarray([1, 1])), ["format_version", "one integer"]),
        (dict(horizon=np.asarray("twenty")), ["horizon", "one integer"]),
        (dict(horizon=np.asarray(20.7)), ["horizon", "one integer"]),
        (dict(env=np.asarray([1, 2])), ["env", "one string"]),
        (dict(rewards=lambda x: x.astype(str)), ["rewards", "real numbers"]),
        (dict(behaviour_probs=lambda x: x.astype(str)), ["behaviour_probs", "real numbers"]),
        (dict(obs=lambda x: np.full(x.shape, np.nan, np.float32)), ["obs", "NaN or infinite observations"]),
        # Values checked as the estimators read them (float32, int32), not as stored:
        (dict(actions=lambda x: x.astype(np.int64) + 2**32), ["actions", "within int32"]),  # would wrap to x
        (dict(rewards=lambda x: np.where(x != 0, 1e39, 0.0)), ["rewards", "NaN or infinite rewards"]),
        (dict(behaviour_probs=lambda x: np.full(x.shape, 1e-46)), ["behaviour_probs", "(0, 1]"]),  # 0 as float32
        (dict(obs=lambda x: np.full(x.shape, 1e300)), ["obs", "NaN or infinite observations"]),
        (dict(behaviour_log_probs=np.zeros((1, 1), np.float32)), ["behaviour_log_probs", "holds one of the two"]),
        (dict(weights=np.ones(3)), ["weights", "not a logged-data key"]),
    ],
)
def test_bad_logged_data_exit_2_with_one_line(cli, logged, tmp_path, changes, words):
    bad = rewrite(logged, tmp_path / "bad.npz", **changes)
    result = cli("ope", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--data", bad, "--estimators", "tis")
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.npz" in lines[0] and "Traceback" not in result.output
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_a_file_giving_an_array_twice_is_refused(cli, logged, tmp_path):
    """numpy keeps an .npz's last entry of a name and another reader may keep its first: a file
    holding `rewards` twice (the second all 1000) is bad input, not an estimate from either copy."""
    import zipfile

    twice = tmp_path / "twice.npz"
    with zipfile.ZipFile(logged) as source, zipfile.ZipFile(twice, "w") as target:
        for member in source.infolist():
            target.writestr(member.filename, source.read(member))
        buffer = io.BytesIO()
        with np.load(logged) as npz:
            np.save(buffer, np.full_like(npz["rewards"], 1000.0))
        with pytest.warns(UserWarning, match="Duplicate name"):
            target.writestr("rewards.npy", buffer.getvalue())
    result = cli("ope", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--data", twice, "--estimators", "tis")
    assert result.exit_code == 2 and "holds array 'rewards' twice" in result.stderr, result.output


def test_unreadable_data_files_exit_2(cli, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, obs=np.asarray([{"a": 1}], dtype=object))  # loading it would need pickle
    for path, words in (
        (tmp_path / "missing.npz", "no such"),
        (garbage, "not a readable"),
        (pickled, "holds Python objects"),
    ):
        result = cli("ope", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--data", path)
        assert result.exit_code == 2 and words in result.stderr and path.name in result.stderr, result.output


def test_log_makes_the_folders_of_its_output(cli, tmp_path):
    out = tmp_path / "runs" / "logged" / "data.npz"
    args = ("log", GRIDWORLD / "safe-train-1.ckpt", "--suite", GRIDWORLD_SUITE, "--episodes", "4")
    result = cli(*args, "--out", out)
    assert result.exit_code == 0 and out.is_file(), result.output
    (tmp_path / "a-file").write_text("x")
    under_a_file = cli(*args, "--out", tmp_path / "a-file" / "data.npz")
    assert under_a_file.exit_code == 2 and "is not a folder" in under_a_file.stderr


def test_the_bootstrap_draws_in_chunks_when_all_resamples_would_not_fit(monkeypatch):
    """Below the limit every resample is drawn at once (a seed's draws as before); above it the same
    number of resamples comes in chunks, each row still N draws with replacement."""
    import jax

    from evagate.ope import bootstrap

    key = jax.random.PRNGKey(0)
    (whole,) = list(bootstrap.resample_chunks(key, 10, 7))
    np.testing.assert_array_equal(whole, bootstrap.resample_weights(key, 10, 7))
    monkeypatch.setattr(bootstrap, "MAX_RESAMPLED_DRAWS", 30)
    chunks = list(bootstrap.resample_chunks(key, 10, 7))
    assert [chunk.shape for chunk in chunks] == [(3, 10), (3, 10), (1, 10)]
    rows = np.concatenate(chunks)
    np.testing.assert_array_equal(rows.sum(axis=1), 10)
    assert len({tuple(row) for row in rows}) > 1  # the chunks are not copies of one draw


def test_unknown_estimator_and_existing_output(cli, logged):
    result = cli("ope", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--data", logged, "--estimators", "mis")
    assert result.exit_code == 2 and "mis" in result.stderr and "fqe" in result.stderr
    again = cli("log", GRIDWORLD / "safe-train-1.ckpt", "--suite", GRIDWORLD_SUITE, "--out", logged)
    assert again.exit_code == 2 and "already exists" in again.stderr


def test_compare_puts_the_predictor_beside_ope_and_the_truth(cli, logged, tmp_path):
    """Risky: J = -10 by Monte Carlo (deterministic), the G.1 predictor says -8/3 (error 22/3; its 3
    in-sample policies support no finite interval, so both cover), WIS recovers -10 exactly."""
    out = tmp_path / "compare.json"
    result = cli(
        "compare",
        GRIDWORLD / "risky.ckpt",
        "--suite",
        GRIDWORLD_SUITE,
        "--predictor",
        GRIDWORLD / "predictor.ckpt",
        "--data",
        logged,
        "--estimators",
        "tis,wis",
        "--episodes",
        "50",
        "--json",
        out,
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["j_mc"] == pytest.approx(-10.0) and report["episodes"] == 50
    rows = {row["method"]: row for row in report["rows"]}
    assert list(rows) == ["predictor", "predictor/conformal", "tis", "wis"]
    # 3 in-sample calibration policies cannot support a 95% conformal interval: it is unbounded.
    assert rows["predictor/conformal"]["low"] == "-Infinity" and rows["predictor/conformal"]["covered"] is True
    assert rows["predictor"]["estimate"] == pytest.approx(-8 / 3, abs=1e-5)
    assert rows["predictor"]["abs_error"] == pytest.approx(22 / 3, abs=1e-5) and rows["predictor"]["covered"] is True
    assert rows["predictor"]["low"] == "-Infinity" and rows["predictor"]["high"] == "Infinity"
    assert rows["wis"]["abs_error"] == pytest.approx(0.0, abs=1e-4) and rows["wis"]["covered"] is True
    assert rows["tis"]["covered"] is True
    # The predictor's row says where its calibration came from, as verify's and assess's do.
    provenance = json.loads(
        cli("verify", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--episodes", "2", "--json", "-").stdout
    )["estimate"]["provenance"]
    assert rows["predictor"]["interval"].startswith("lemma-3.2, calibrated on 3 policies")
    assert rows["predictor"]["interval"].endswith(f"({provenance})")


def test_compare_needs_something_to_compare(cli, tmp_path):
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    result = cli("compare", GRIDWORLD / "risky.ckpt", "--suite", unpinned, "--episodes", "0")
    assert result.exit_code == 2 and "nothing to compare" in result.stderr


def test_each_bootstrap_refit_of_fqe_starts_from_its_own_initialisation(logged):
    """Two refits on the same weights: a shared initialisation (and minibatch stream) would give
    the same fit twice; their own give two fits whose estimates differ but agree to within the
    fit's own noise."""
    import jax
    import jax.numpy as jnp

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.ope.data import load_logged
    from evagate.ope.evaluate import model_refits_fn, prepare
    from evagate.ope.fqe import FQEConfig
    from evagate.suite import load_suite

    ctx = SuiteContext.build(load_suite(GRIDWORLD_SUITE))
    inputs = prepare(load_bundle(GRIDWORLD / "risky.ckpt"), ctx, load_logged(logged))
    weights = jnp.ones((2, inputs.actions.shape[0]))
    refits = jax.device_get(model_refits_fn(FQEConfig())(inputs, weights, jax.random.PRNGKey(0)))
    first, second = (float(x) for x in refits["fqe"])
    assert first != second and abs(first - second) < 1.0, (first, second)
    assert list(refits["backups"]) and all(100 <= b <= 200 for b in refits["backups"])


def test_ope_warns_of_few_effective_trajectories_coarse_intervals_and_unconverged_fits():
    from evagate.ope.evaluate import ope_warnings
    from evagate.report.record import FQERecord

    assert ope_warnings(("tis", "wis"), 1000, 500.0, 20, None) == []
    (few,) = ope_warnings(("tis", "pdis"), 1000, 5.0, 20, None)  # 5 of 1000: under 10% and under 10
    assert "5.0 of 1000 trajectories" in few and "TIS and PDIS" in few
    assert ope_warnings(("tis",), 50, 9.0, 20, None) and not ope_warnings(("tis",), 50, 11.0, 20, None)
    assert ope_warnings(("fqe",), 1000, 1.0, 20, None)[0].startswith(
        "the FQE intervals are percentile intervals over 20"
    )
    assert ope_warnings(("fqe",), 1000, 1.0, 200, None) == []  # FQE alone reads no weights; 200 refits are enough
    stuck = FQERecord(backups=400, converged=False)
    assert ope_warnings(("fqe",), 1000, 1.0, 200, stuck) == [
        "FQE did not converge in 400 Bellman backups: its estimate was still moving"
    ]


def test_a_policy_whose_distribution_is_nan_at_logged_states_has_no_estimate(logged):
    """NaN probabilities at some logged states make NaN importance weights, which the estimators
    would take for weights of zero ("no logged trajectory has weight > 0"): refused, exit 3."""
    import dataclasses

    import jax.numpy as jnp

    from evagate.api import suite_context
    from evagate.bundle import load_bundle
    from evagate.errors import RuntimeFailure
    from evagate.ope.data import load_logged
    from evagate.ope.evaluate import prepare

    risky = load_bundle(GRIDWORLD / "risky.ckpt")
    data = load_logged(logged)
    start = jnp.asarray(data.obs[0, 0])  # every episode starts in the same cell

    @dataclasses.dataclass(frozen=True)
    class NaNAtStart(type(risky.policy)):
        def action_probs(self, params, obs):  # the start cell has no distribution
            return jnp.where(jnp.all(obs == start), jnp.nan, super().action_probs(params, obs))

    broken = dataclasses.replace(risky, policy=NaNAtStart(**risky.policy.config()))
    ctx = suite_context(GRIDWORLD_SUITE)
    steps = min(data.obs.shape[1], ctx.loaded.suite.deployment.horizon)
    logged_steps = np.arange(steps)[None, :] < np.minimum(data.lengths, steps)[:, None]
    at_start = np.all(data.obs[:, :steps] == data.obs[0, 0], axis=-1) & logged_steps  # visits of the start cell
    expected = f"NaN or infinite at {at_start.sum()} of {logged_steps.sum()} logged steps"
    with pytest.raises(RuntimeFailure, match=expected) as refused:
        prepare(broken, ctx, data)
    assert refused.value.file == str(risky.path)
    prepare(risky, ctx, data)  # the policy itself is defined everywhere
