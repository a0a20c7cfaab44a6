"""evagate.population.zoo: a reference population built, split by group, resumed, and used to fit and
calibrate a gate; perturbations of a policy; the shipped MinAtar gates against fresh
initialisations and the uniform policy."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import ROOT, pinned, release_compiled_kernels, suite_variant
from evagate.bundle import load_bundle
from evagate.nets.gaussian import GaussianMLPPolicy, MixedGaussianPolicy, gaussian_log_prob
from evagate.nets.kinds import action_fingerprint, policy_from_config
from evagate.nets.policy import CategoricalMLPPolicy, MixedCategoricalPolicy, shared_kernel_form
from evagate.population.zoo import ZooRecipe, group_splits, member_specs, with_temperature
from evagate.suite import load_suite

BREAKOUT = ROOT / "suites" / "breakout.yaml"
TINY = dict(runs=2, steps=12_800, stages=2, fresh=1, states=8)  # two updates of 64 x 100 steps per run


def test_member_specs_cover_stages_perturbations_fresh_and_uniform():
    recipe = ZooRecipe(
        seeds=(1, 2), stages=4, temperatures=(2.0, 3.0), noise=(0.5,), epsilons=(0.5,), favour=(0.5,), fresh=3
    )
    specs = member_specs(recipe)
    names = [spec.name for spec in specs]
    # per run: 4 stages, and 5 perturbations of stages 2 and 4; then 3 fresh and the uniform policy
    assert len(specs) == 2 * (4 + 2 * 5) + 3 + 1
    assert "run1-stage2-temp3" in names and "run2-stage4-favour0.5" in names and "run1-stage1-temp2" not in names
    assert {spec.group for spec in specs if spec.name.startswith("run1")} == {"run1"}
    assert names[-1] == "uniform" and len(names) == len(set(names))


def test_groups_split_deterministically_and_whole():
    recipe = ZooRecipe(split_seed=4)
    groups = [f"g{i}" for i in range(20)]
    splits = group_splits(groups, recipe)
    assert splits == group_splits(list(reversed(groups)), recipe)  # the order given does not matter
    counts = {name: sum(s == name for s in splits.values()) for name in ("fit", "calibration", "test")}
    assert counts == {"fit": 8, "calibration": 5, "test": 7}
    assert group_splits(groups, ZooRecipe(split_seed=5)) != splits


def test_a_split_of_zero_gives_that_split_no_group():
    groups = [f"g{i}" for i in range(20)]

    def counts(split):
        splits = group_splits(groups, ZooRecipe(split=split))
        return tuple(sum(s == name for s in splits.values()) for name in ("fit", "calibration", "test"))

    assert counts((0.0, 1.0, 0.0)) == (0, 20, 0)
    assert counts((0.5, 0.5, 0.0)) == (10, 10, 0)
    assert counts((0.0, 0.25, 0.75)) == (0, 5, 15)
    assert counts((1.0, 0.0, 0.0)) == (20, 0, 0)
    assert counts((0.4, 0.25, 0.35)) == (8, 5, 7)  # every fraction above 0: as before


@pytest.mark.parametrize("split", ["0,1", "0.5,0.5,0.5", "-0.5,1,0.5", "a,b,c"])
def test_a_bad_split_is_one_line_naming_the_option(cli, tmp_path, split):
    result = cli("zoo", "build", "--suite", BREAKOUT, "--out", tmp_path / "z.zoo", "--split", split)
    assert result.exit_code == 2 and "--split" in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / "z.zoo").exists()


def _manifest(**member):
    return {
        "format": 1,
        "suite": "breakout",
        "protocol_sha256": "0" * 64,
        "recipe": {},
        "seed": 0,
        "members": {
            "m": {
                "group": "run1",
                "split": "fit",
                "origin": {"kind": "stage"},
                "bundle": "policies/m.ckpt",
                "sha256": "1" * 64,
                "measurement": "measurements/m.npz",
                "measurement_sha256": "2" * 64,
                "value": 1.5,
                "value_se": 0.1,
                "episodes": 16,
                "assessment_returns": [0.0, 1.0],
                **member,
            }
        },
    }


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"split": "training"}, "members.m.split", "'fit', 'calibration' or 'test'"),
        ({"bundle": "../../victim.ckpt"}, "members.m.bundle", "inside the zoo folder"),
        ({"measurement": "/etc/passwd"}, "members.m.measurement", "inside the zoo folder"),
        ({"value": "high"}, "members.m.value", "valid number"),
        ({"value": float("nan")}, "members.m.value", "finite number"),
        ({"value_se": -0.1}, "members.m.value_se", "greater than or equal to 0"),
        ({"assessment_returns": [0.0, float("inf")]}, "members.m.assessment_returns.1", "finite number"),
    ],
)
def test_a_malformed_zoo_manifest_is_one_line_naming_the_field(cli, tmp_path, change, field, words):
    from evagate.population.manifest import read_manifest

    folder = tmp_path / "x.zoo"
    folder.mkdir()
    (folder / "zoo.json").write_text(json.dumps(_manifest()))
    assert read_manifest(folder).members["m"].value == 1.5  # the unchanged manifest reads
    (folder / "zoo.json").write_text(json.dumps(_manifest(**change)))
    result = cli("zoo", "show", folder)
    assert result.exit_code == 2 and result.stderr.count("\n") == 1, result.output
    assert field in result.stderr and words in result.stderr, result.stderr


def test_a_zoo_with_no_member_measured_yet_shows_as_such(cli, tmp_path):
    folder = tmp_path / "x.zoo"
    folder.mkdir()
    (folder / "zoo.json").write_text(json.dumps({**_manifest(), "members": {}}))
    result = cli("zoo", "show", folder)
    assert result.exit_code == 0 and "no members measured yet" in result.stdout, result.output


def test_more_stages_than_training_updates_is_refused_before_any_work(cli, tmp_path):
    """6,400 steps are one update of Breakout's 64 x 100: two stages would fall on it twice."""
    out = tmp_path / "z.zoo"
    result = cli("zoo", "build", "--suite", BREAKOUT, "--out", out, "--steps", "6400", "--stages", "2")
    assert result.exit_code == 2 and "--stages" in result.stderr and "12,800" in result.stderr, result.output
    assert not out.exists()


def test_a_design_that_no_budget_allows_is_refused_before_the_search(cli, tmp_path):
    args = ("suite", "design", "--suite", BREAKOUT, "--zoo", tmp_path / "none.zoo", "--out", tmp_path / "d.yaml")
    result = cli(*args, "--budgets", "5,9", "--horizons", "10,20", "--rollouts", "1")
    assert result.exit_code == 2 and "--budgets" in result.stderr and "costs 10 steps" in result.stderr
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "keep.txt").write_text("mine")
    into_folder = cli(*args[:-2], "--out", tmp_path / "folder", "--overwrite", "--budgets", "20")
    assert into_folder.exit_code == 2 and "is a folder" in into_folder.stderr, into_folder.output
    assert (tmp_path / "folder" / "keep.txt").read_text() == "mine"


def test_a_measurement_whose_arrays_do_not_fit_together_is_one_error(tmp_path):
    """Three deployment returns for two deployment states: refused naming the file, not a traceback."""
    import hashlib

    from evagate.errors import InputError
    from evagate.population.manifest import member_record, read_manifest

    folder = tmp_path / "x.zoo"
    (folder / "measurements").mkdir(parents=True)
    path = folder / "measurements" / "m.npz"
    np.savez(
        path,
        start_obs=np.zeros((2, 4), np.float32),
        assessment_returns=np.zeros(2),
        query_obs=np.zeros((2, 4), np.float32),
        deployment_returns=np.zeros((3, 2)),
        gate_query_obs=np.zeros((5, 4), np.float32),
    )
    manifest = _manifest(measurement_sha256=hashlib.sha256(path.read_bytes()).hexdigest())
    (folder / "zoo.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="inconsistent shapes: deployment returns") as error:
        member_record(folder, read_manifest(folder), "m")
    assert "m.npz" in error.value.one_line()


def test_temperature_divides_the_logits_and_mixing_moves_probability():
    policy = CategoricalMLPPolicy(observation_shape=(4,), num_actions=3, hidden=8, layers=2)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    params["params"]["Dense_4"]["bias"] = np.array([1.0, 0.0, -1.0], np.float32)
    obs = np.zeros((1, 4), np.float32)
    logits = policy.logits_and_value(params, obs[0])[0]
    hot = policy.logits_and_value(with_temperature(policy, params, 2.0), obs[0])[0]
    np.testing.assert_allclose(hot, np.asarray(logits) / 2.0, rtol=1e-6)
    base = np.asarray(action_fingerprint(policy, params, obs))[0]
    mixed = MixedCategoricalPolicy(**policy.config(), epsilon=0.3, favoured_action=2, favour=0.2)
    probs = np.asarray(action_fingerprint(mixed, params, obs))[0]
    np.testing.assert_allclose(probs, 0.5 * base + 0.1 + np.array([0.0, 0.0, 0.2]), rtol=1e-6)
    with pytest.raises(TypeError):
        MixedCategoricalPolicy(**policy.config(), epsilon=0.7, favour=0.5)


@pytest.mark.slow
def test_gaussian_perturbations_scale_the_std_and_mix_with_the_box():
    policy = GaussianMLPPolicy(observation_shape=(3,), action_dim=2, hidden=8, layers=1)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    obs = np.array([[0.3, -1.0, 2.0]], np.float32)
    mean, std = (np.asarray(x)[0] for x in policy.action_moments(params, obs))
    hot_mean, hot_std = (np.asarray(x)[0] for x in policy.action_moments(with_temperature(policy, params, 3.0), obs))
    np.testing.assert_allclose(hot_std, 3.0 * std, rtol=1e-5)
    np.testing.assert_allclose(hot_mean, mean, rtol=1e-6)

    corner = (1.0, -1.0)
    mixed = MixedGaussianPolicy(**policy.config(), epsilon=0.4, favoured_action=corner, favour=0.5)
    # Samples: 40% uniform on the box, 60% Gaussian around the mean pulled half-way to the corner.
    keys = jax.random.split(jax.random.PRNGKey(1), 40_000)
    actions = np.asarray(jax.vmap(lambda k: mixed.action(params, obs[0], k))(keys))
    pulled = 0.5 * mean + 0.5 * np.array(corner)
    expected_mean = 0.6 * pulled
    expected_var = 0.6 * (std**2 + pulled**2) + 0.4 / 3.0 - expected_mean**2
    np.testing.assert_allclose(actions.mean(0), expected_mean, atol=0.02)
    np.testing.assert_allclose(actions.var(0), expected_var, rtol=0.03)
    fingerprint = np.asarray(action_fingerprint(mixed, params, obs))[0]
    np.testing.assert_allclose(fingerprint, np.concatenate([expected_mean, np.sqrt(expected_var)]), rtol=1e-5)
    # The density: the mixture of the two components, and the Gaussian's alone outside the box.
    inside, outside = np.array([0.2, -0.5], np.float32), np.array([1.5, 0.0], np.float32)
    gauss = lambda a: float(np.exp(gaussian_log_prob(pulled, np.log(std), a)))
    np.testing.assert_allclose(
        float(np.exp(mixed.log_prob(params, obs[0], inside))), 0.6 * gauss(inside) + 0.4 / 4.0, rtol=1e-5
    )
    np.testing.assert_allclose(float(np.exp(mixed.log_prob(params, obs[0], outside))), 0.6 * gauss(outside), rtol=1e-5)
    with pytest.raises(TypeError):
        MixedGaussianPolicy(**policy.config(), favoured_action=(2.0, 0.0), favour=0.5)


def test_a_mixture_in_its_kernel_form_acts_as_its_stored_form():
    """`shared_kernel_form` moves the mixing weights into the parameters: the mixtures of one base
    become one policy, each acting by its own weights (expected values from the base's outputs)."""
    policy = CategoricalMLPPolicy(observation_shape=(4,), num_actions=3, hidden=8, layers=2)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    params["params"]["Dense_4"]["bias"] = np.array([1.0, 0.0, -1.0], np.float32)
    obs = np.array([0.5, -0.2, 0.1, 1.0], np.float32)
    base = np.asarray(jax.nn.softmax(policy.logits_and_value(params, obs)[0]))
    value = float(policy.value(params, obs))
    shared_forms = set()
    for epsilon, favour, favoured in [(0.3, 0.2, 2), (0.0, 0.5, 1), (1.0, 0.0, 0), (0.0, 0.0, 0)]:
        mixed = MixedCategoricalPolicy(**policy.config(), epsilon=epsilon, favoured_action=favoured, favour=favour)
        shared, shared_params = shared_kernel_form(mixed, params)
        shared_forms.add(shared)
        expected = (1 - epsilon - favour) * base + epsilon / 3 + favour * np.eye(3)[favoured]
        np.testing.assert_allclose(np.asarray(shared.action_probs(shared_params, obs)), expected, rtol=1e-6)
        log_pi, _, shared_value = shared.evaluate(shared_params, obs, np.int32(1))
        np.testing.assert_allclose(float(log_pi), np.log(expected[1]), rtol=1e-5)
        assert float(shared_value) == pytest.approx(value, rel=1e-6)
    assert len(shared_forms) == 1

    gaussian = GaussianMLPPolicy(observation_shape=(3,), action_dim=2, hidden=8, layers=1)
    g_params = jax.device_get(gaussian.init(jax.random.PRNGKey(0)))
    g_obs = np.array([0.3, -1.0, 2.0], np.float32)
    mean, std = (np.asarray(x) for x in gaussian.action_moments(g_params, g_obs))
    inside = np.array([0.2, -0.5], np.float32)
    shared_forms = set()
    for epsilon, favour in [(0.4, 0.5), (0.0, 0.5), (1.0, 0.0), (0.0, 0.0)]:
        corner = np.array([1.0, -1.0])
        mixed = MixedGaussianPolicy(**gaussian.config(), epsilon=epsilon, favoured_action=tuple(corner), favour=favour)
        shared, shared_params = shared_kernel_form(mixed, g_params)
        shared_forms.add(shared)
        pulled = (1 - favour) * mean + favour * corner
        density = (1 - epsilon) * float(np.exp(gaussian_log_prob(pulled, np.log(std), inside))) + epsilon / 4
        np.testing.assert_allclose(float(np.exp(shared.log_prob(shared_params, g_obs, inside))), density, rtol=1e-5)
        moments = np.concatenate([np.asarray(x) for x in shared.action_moments(shared_params, g_obs)])
        stored = np.concatenate([np.asarray(x) for x in mixed.action_moments(g_params, g_obs)])
        np.testing.assert_allclose(moments, stored, rtol=1e-6)
        key = jax.random.PRNGKey(3)
        np.testing.assert_allclose(
            np.asarray(shared.action(shared_params, g_obs, key)),
            np.asarray(mixed.action(g_params, g_obs, key)),
            rtol=1e-6,
        )
    assert len(shared_forms) == 1
    with pytest.raises(TypeError, match="weights_in_params"):  # the kernel form is never read from a bundle
        policy_from_config("gaussian-mlp-mix", {**shared.config()})


@pytest.mark.slow
def test_the_mixtures_of_one_base_run_one_compiled_rollout():
    from evagate.envs.registry import make_env
    from evagate.envs.rollout import deployment_fn
    from evagate.evaluation.rollouts import rollouts_for

    env = make_env("gymnax:CartPole-v1")
    policy = CategoricalMLPPolicy(observation_shape=env.observation_shape, num_actions=2, hidden=8, layers=1)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    rollouts, key = rollouts_for(env), jax.random.PRNGKey(5)
    compiled_before = deployment_fn.cache_info().currsize
    for epsilon, favour in [(0.5, 0.0), (0.0, 0.5), (0.2, 0.3)]:
        mixed = MixedCategoricalPolicy(**policy.config(), epsilon=epsilon, favoured_action=1, favour=favour)
        _, returns, _ = rollouts.deployment(mixed, params, key, 30, 0.99, 8)
        own = deployment_fn(env, mixed, 30, 0.99, 8)(params, env.default_params(), key)[1]  # its own program
        np.testing.assert_allclose(returns, np.asarray(own), rtol=1e-6)
    assert deployment_fn.cache_info().currsize == compiled_before + 1 + 3  # one shared, three of their own


@pytest.fixture(scope="module")
def tiny_zoo(tmp_path_factory):
    """A tiny Breakout zoo (two 2-update runs) built through the CLI."""
    from typer.testing import CliRunner

    from evagate.cli import app

    folder = tmp_path_factory.mktemp("zoo") / "tiny.zoo"
    args = ["zoo", "build", "--suite", str(BREAKOUT), "--out", str(folder)] + [
        f"--{key.replace('_', '-')}={value}" for key, value in TINY.items()
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return folder, args


@pytest.mark.slow
def test_zoo_build_measures_every_member_and_resumes(tiny_zoo, cli):
    folder, args = tiny_zoo
    manifest = json.loads((folder / "zoo.json").read_text())
    members = manifest["members"]
    assert len(members) == 2 * (2 + 2 * 4) + 1 + 1
    uniform = members["uniform"]
    assert uniform["episodes"] == 16 and len(uniform["assessment_returns"]) == 5
    assert load_bundle(folder / uniform["bundle"]).policy.kind == "uniform-random"
    by_group = {}
    for member in members.values():
        by_group.setdefault(member["group"], set()).add(member["split"])
    assert all(len(splits) == 1 for splits in by_group.values())  # a group is never split
    # Resume: a member whose record is lost is measured again, identically; the others are kept.
    name = "run7000-stage2-temp3"
    lost = members.pop(name)
    (folder / "zoo.json").write_text(json.dumps(manifest))
    leftover = folder / "policies" / f".{name}.ckpt.tmp-0123abcd"  # as a kill mid-write leaves it
    leftover.mkdir()
    result = cli(*args)
    assert result.exit_code == 0, result.output
    assert not leftover.exists()
    again = json.loads((folder / "zoo.json").read_text())["members"][name]
    assert again["value"] == lost["value"] and again["measurement_sha256"] == lost["measurement_sha256"]
    shown = cli("zoo", "show", folder)
    assert shown.exit_code == 0 and f"{len(members) + 1} members for suite 'breakout'" in shown.stdout
    assert cli("zoo", "show", folder / "policies").exit_code == 2  # not a zoo
    # Another recipe in the same folder is refused.
    other = cli(*[a if not a.startswith("--fresh") else "--fresh=2" for a in args])
    assert other.exit_code == 2 and "another suite protocol or recipe" in other.stderr


@pytest.mark.slow
def test_a_killed_training_run_continues_from_its_last_stage(tiny_zoo, tmp_path):
    """A build killed after a run's first stage resumes from that stage's checkpoint, and its last
    stage is the uninterrupted build's to the bit."""
    from evagate.evaluation.measure import SuiteContext
    from evagate.population.zoo import build_zoo
    from evagate.suite import load_suite

    folder, _ = tiny_zoo
    ctx = SuiteContext.build(load_suite(BREAKOUT))
    recipe = ZooRecipe(seeds=(7000, 7001), **{k: v for k, v in TINY.items() if k != "runs"})

    class Killed(Exception):
        pass

    def killed_after_stage_one(message):
        if "stage 1 of 2" in message:
            raise Killed

    resumed = tmp_path / "resumed.zoo"
    with pytest.raises(Killed):
        build_zoo(resumed, ctx, recipe, progress=killed_after_stage_one)
    assert (resumed / "training" / "runs7000-7001").is_dir()  # the checkpoint the rerun continues from
    assert not (resumed / "policies" / "run7000-stage2.ckpt").exists()
    messages = []
    build_zoo(resumed, ctx, recipe, progress=messages.append)
    assert not any("stage 1 of 2" in m for m in messages)  # the first update was not trained again
    assert any("stage 2 of 2" in m for m in messages)
    assert not (resumed / "training").exists()
    for name in ("run7000-stage2", "run7001-stage2"):
        assert load_bundle(resumed / "policies" / f"{name}.ckpt").sha256 == (
            load_bundle(folder / "policies" / f"{name}.ckpt").sha256
        )


@pytest.mark.slow
def test_fit_and_calibrate_from_a_zoo_give_a_zoo_calibrated_gate(tiny_zoo, cli, tmp_path):
    folder, _ = tiny_zoo
    predictor = tmp_path / "gate.ckpt"
    assert cli("fit", "--suite", BREAKOUT, "--zoo", folder, "--out", predictor).exit_code == 0
    fitted = load_bundle(predictor)
    assert fitted.predictor.config()["fingerprint_size"] == 5 * 3
    assert fitted.metadata.calibration["provenance"] == "in-sample"
    result = cli("calibrate", predictor, "--suite", BREAKOUT, "--zoo", folder)
    assert result.exit_code == 0, result.output
    calibration = load_bundle(predictor).metadata.calibration
    manifest = json.loads((folder / "zoo.json").read_text())
    expected = sorted(n for n, m in manifest["members"].items() if m["split"] == "calibration")
    assert calibration["provenance"] == "zoo" and len(calibration["policies"]) == len(expected)
    assert all(
        "fingerprint" in e and "gate_j_hat" in e and "debiased_squared_error" in e for e in calibration["policies"]
    )
    # The fit's own members cannot calibrate it.
    fit_member = sorted(n for n, m in manifest["members"].items() if m["split"] == "fit")[0]
    refused = cli("calibrate", predictor, "--suite", BREAKOUT, "--policies", folder / "policies" / f"{fit_member}.ckpt")
    assert refused.exit_code == 2 and "fitted on" in refused.stderr
    # A zoo measured on another protocol is refused.
    h30 = ROOT / "suites" / "breakout-h30.yaml"
    wrong = cli("fit", "--suite", h30, "--zoo", folder, "--out", tmp_path / "x.ckpt")
    assert wrong.exit_code == 2 and "another deployment/assessment protocol" in wrong.stderr


@pytest.mark.slow
def test_a_zoo_of_calibration_runs_extends_another_zoos_calibration(tiny_zoo, cli, tmp_path):
    """`--split 0,1,0 --fresh 0 --no-uniform`: a zoo of other training runs, all calibration, whose
    members `calibrate --append` adds to the gate's calibration and novelty reference, each once."""
    folder, _ = tiny_zoo
    extra = tmp_path / "extra.zoo"
    args = ["zoo", "build", "--suite", BREAKOUT, "--out", extra, "--runs=1", "--first-run-seed=7100"]
    args += ["--steps=12800", "--stages=2", "--fresh=0", "--no-uniform", "--split=0,1,0", "--states=8"]
    built = cli(*args)
    assert built.exit_code == 0, built.output
    added = json.loads((extra / "zoo.json").read_text())["members"]
    assert len(added) == 2 + 2 * 4 and {m["split"] for m in added.values()} == {"calibration"}  # stages 1, 2 perturbed
    assert all(name.startswith("run7100-") for name in added)
    predictor = tmp_path / "gate.ckpt"
    assert cli("fit", "--suite", BREAKOUT, "--zoo", folder, "--out", predictor).exit_code == 0
    assert cli("calibrate", predictor, "--suite", BREAKOUT, "--zoo", folder).exit_code == 0
    first = {e["sha256"] for e in load_bundle(predictor).metadata.calibration["policies"]}
    result = cli("calibrate", predictor, "--suite", BREAKOUT, "--zoo", extra, "--append")
    assert result.exit_code == 0, result.output
    calibration = load_bundle(predictor).metadata.calibration
    assert calibration["provenance"] == "zoo"
    assert {e["sha256"] for e in calibration["policies"]} == first | {m["sha256"] for m in added.values()}
    assert len(calibration["policies"]) == len(first) + len(added)
    report = tmp_path / "report.json"
    candidate = folder / "policies" / "fresh-0.ckpt"
    unpinned = suite_variant(tmp_path, BREAKOUT, predictor=None)
    assessed = cli("assess", candidate, "--suite", unpinned, *pinned(predictor), "--json", report)
    assert assessed.exit_code in (0, 1), assessed.output
    assert json.loads(report.read_text())["in_distribution"]["calibration_policies"] == len(first) + len(added)
    again = cli("calibrate", predictor, "--suite", BREAKOUT, "--zoo", extra, "--append")
    assert again.exit_code == 2 and "already in the predictor's calibration record" in again.stderr


@pytest.mark.slow
def test_a_tampered_measurement_is_refused(tiny_zoo, cli, tmp_path):
    import shutil

    folder, _ = tiny_zoo
    copy = tmp_path / "copy.zoo"
    shutil.copytree(folder, copy)
    manifest = json.loads((copy / "zoo.json").read_text())
    name = sorted(n for n, m in manifest["members"].items() if m["split"] == "fit")[0]
    victim = copy / manifest["members"][name]["measurement"]
    victim.write_bytes(victim.read_bytes()[:-5] + b"xxxxx")
    result = cli("fit", "--suite", BREAKOUT, "--zoo", copy, "--out", tmp_path / "p.ckpt")
    assert result.exit_code == 2 and "fails its SHA-256 check" in result.stderr and not (tmp_path / "p.ckpt").exists()
    # A member's bundle swapped for another (valid) bundle: its recorded J is not this policy's.
    swapped = tmp_path / "swapped.zoo"
    shutil.copytree(folder, swapped)
    shutil.rmtree(swapped / manifest["members"][name]["bundle"])
    shutil.copytree(swapped / manifest["members"]["uniform"]["bundle"], swapped / manifest["members"][name]["bundle"])
    again = cli("zoo", "remeasure", swapped, "--base-suite", BREAKOUT, "--suite", BREAKOUT, "--out", tmp_path / "r.zoo")
    assert again.exit_code == 2 and "is not the bundle the zoo measured" in again.stderr, again.output


@pytest.mark.slow
def test_a_fit_split_of_one_training_run_fits_without_cross_validation(tiny_zoo, cli, tmp_path):
    """As a zoo build stopped early leaves it: every fit member from one run, so no group is left
    to validate on; the fit still writes its bundle and says so, rather than failing after it."""
    import shutil

    folder, _ = tiny_zoo
    copy = tmp_path / "one-run.zoo"
    shutil.copytree(folder, copy)
    manifest = json.loads((copy / "zoo.json").read_text())
    for member in manifest["members"].values():
        if member["split"] == "fit":
            member["group"] = "run7000"
    (copy / "zoo.json").write_text(json.dumps(manifest))
    out = tmp_path / "p.ckpt"
    fitted = cli("fit", "--suite", BREAKOUT, "--zoo", copy, "--kind", "neighbours", "--out", out)
    assert fitted.exit_code == 0 and "not cross-validated: the fit split holds one training-run group" in (
        fitted.stdout
    ), fitted.output
    assert out.is_dir()


def with_more_fit_members(folder, tmp_path):
    """A copy of the zoo in which everything but the test split counts as fit: more members for a
    design's search."""
    import shutil

    manifest = json.loads((folder / "zoo.json").read_text())
    bigger = tmp_path / "bigger.zoo"
    shutil.copytree(folder, bigger)
    for member in manifest["members"].values():
        member["split"] = "fit" if member["split"] != "test" else "test"
    (bigger / "zoo.json").write_text(json.dumps(manifest))
    return bigger


@pytest.mark.slow
def test_design_and_remeasure_give_a_suite_the_zoo_can_gate(tiny_zoo, cli, tmp_path):
    """A design within a 40-step budget on the tiny zoo: the suite it writes validates and spends at
    most the budget; the zoo remeasured for it keeps every member's J and split; a suite that
    deploys differently is refused."""
    import yaml

    folder, _ = tiny_zoo
    out = tmp_path / "designed.yaml"
    bigger = with_more_fit_members(folder, tmp_path)
    result = cli(
        "suite",
        "design",
        "--suite",
        BREAKOUT,
        "--zoo",
        bigger,
        "--out",
        out,
        "--budgets",
        "20,40",
        "--horizons",
        "10",
        "--rollouts",
        "1,2",
        "--pool",
        "6",
        "--max-states",
        "3",
        "--choose",
        "20",
    )
    assert result.exit_code == 0, result.output
    assert "--choose 20`" in out.read_text().splitlines()[0]
    suite = yaml.safe_load(out.read_text())
    a = suite["assessment"]
    assert a["start_states"] == "designed.states.npz" and (tmp_path / "designed.design.png").exists()
    with np.load(tmp_path / "designed.states.npz") as npz:
        k = len(next(iter(npz.values())))
    assert 1 <= k <= 2 and k * a["horizon"] * a["rollouts_per_state"] <= 20
    assert cli("suite", "validate", out).exit_code == 0
    again = tmp_path / "designed.zoo"
    result = cli("zoo", "remeasure", folder, "--base-suite", BREAKOUT, "--suite", out, "--out", again)
    assert result.exit_code == 0, result.output
    new = json.loads((again / "zoo.json").read_text())
    old = json.loads((folder / "zoo.json").read_text())
    assert new["protocol_sha256"] == load_suite(out).protocol_sha256 != old["protocol_sha256"]
    for name, member in old["members"].items():
        assert new["members"][name]["value"] == member["value"] and new["members"][name]["split"] == member["split"]
        assert len(new["members"][name]["assessment_returns"]) == k
    other = yaml.safe_load(out.read_text())
    other["deployment"]["horizon"] = 100
    elsewhere = tmp_path / "elsewhere" / "designed.yaml"
    elsewhere.parent.mkdir()
    import shutil

    shutil.copy(tmp_path / "designed.states.npz", elsewhere.parent)
    elsewhere.write_text(yaml.safe_dump(other))
    refused = cli(
        "zoo", "remeasure", folder, "--base-suite", BREAKOUT, "--suite", elsewhere, "--out", tmp_path / "x.zoo"
    )
    assert refused.exit_code == 2 and "deploys differently" in refused.stderr


@pytest.mark.slow
def test_a_linear_design_from_deployment_starts_assesses_from_mu_d(tiny_zoo, cli, tmp_path):
    """`--deployment-share 1 --predictor linear`: every pool state is one of mu_D's (Breakout's
    resets: time 0, every brick standing), the suite spends at most the budget, and its header
    records both options; an unknown predictor is bad input."""
    import yaml

    folder, _ = tiny_zoo
    bigger = with_more_fit_members(folder, tmp_path)
    out = tmp_path / "linear.yaml"
    args = ["suite", "design", "--suite", BREAKOUT, "--zoo", bigger, "--out", out, "--budgets", "40"]
    args += ["--horizons", "10,20", "--rollouts", "1", "--pool", "6", "--max-states", "2"]
    result = cli(*args, "--deployment-share", "1", "--predictor", "linear")
    assert result.exit_code == 0, result.output
    header = out.read_text().splitlines()[0]
    assert "--deployment-share 1 --predictor linear" in header, header
    a = yaml.safe_load(out.read_text())["assessment"]
    with np.load(tmp_path / "linear.states.npz") as npz:
        states = {key: npz[key] for key in npz.files}
    k = len(states["time"])
    assert 1 <= k <= 2 and k * a["horizon"] * a["rollouts_per_state"] <= 40
    assert (states["time"] == 0).all() and states["brick_map"][:, 1:4].all(), states["time"]
    unknown = cli(*args[:-2], "--max-states", "2", "--predictor", "forest", "--overwrite")
    assert unknown.exit_code == 2 and "--predictor" in unknown.stderr, unknown.output
    unlisted = cli(*args, "--choose", "30", "--overwrite")
    assert unlisted.exit_code == 2 and "--choose" in unlisted.stderr, unlisted.output
    bad_gamma = cli(*args, "--gammas", "1,0", "--overwrite")
    assert bad_gamma.exit_code == 2 and "--gammas" in bad_gamma.stderr, bad_gamma.output


@pytest.mark.slow
def test_a_design_searches_the_assessment_discount_and_writes_the_one_it_chose(tiny_zoo, cli, tmp_path):
    """`--gammas 1,0.5`: each discount is measured (their error curves differ, so the returns were
    discounted), and the suite assesses with the chosen design's discount, recorded in its header."""
    import re

    import yaml

    folder, _ = tiny_zoo
    bigger = with_more_fit_members(folder, tmp_path)
    out = tmp_path / "discounted.yaml"
    args = ["suite", "design", "--suite", BREAKOUT, "--zoo", bigger, "--out", out, "--budgets", "200"]
    args += ["--horizons", "100", "--rollouts", "1", "--pool", "6", "--max-states", "2", "--predictor", "linear"]
    result = cli(*args, "--gammas", "1,0.5")
    assert result.exit_code == 0, result.output
    curves = dict(
        re.findall(r"H_A 100, M 1, gamma ([\d.]+): cross-validated RMSE on the second draw (.*)", result.stderr)
    )
    assert set(curves) == {"1", "0.5"} and curves["1"] != curves["0.5"], result.stderr
    chosen = re.search(r"budget 200: .*, gamma ([\d.]+) ", result.stdout)
    assert chosen is not None, result.stdout
    header = out.read_text().splitlines()[0]
    assert "--gammas 1,0.5" in header and f", gamma {chosen.group(1)} (" in header, header
    assert yaml.safe_load(out.read_text())["assessment"]["gamma"] == float(chosen.group(1))
    only_half = cli(*args, "--gammas", "0.5", "--overwrite")
    assert only_half.exit_code == 0, only_half.output
    assert yaml.safe_load(out.read_text())["assessment"]["gamma"] == 0.5
    assert load_suite(out).protocol_sha256 != load_suite(BREAKOUT).protocol_sha256


@pytest.mark.slow
def test_a_brax_zoo_perturbs_gaussian_policies_and_fits_a_moments_gate(cli, tmp_path):
    """Reacher, one 2-update run: its copies are Gaussian kinds (the temperature scales the std,
    the mixtures are gaussian-mlp-mix), every member is measured, and the neighbours fit reads
    their fingerprints as action moments; a candidate is then gated without error."""
    reacher = ROOT / "tests" / "assets" / "reacher_short.yaml"  # 50-step episodes: the build runs in seconds
    folder = tmp_path / "reacher.zoo"
    built = cli(
        "zoo",
        "build",
        "--suite",
        reacher,
        "--out",
        folder,
        "--runs",
        "1",
        "--steps",
        "5120",
        "--stages",
        "1",
        "--fresh",
        "1",
        "--states",
        "2",
        "--rollouts-per-state",
        "2",
    )
    assert built.exit_code == 0, built.output
    release_compiled_kernels()  # the build's training and rollout programs are not needed again
    manifest = json.loads((folder / "zoo.json").read_text())
    assert len(manifest["members"]) == 1 + 4 + 1 + 1
    base = load_bundle(folder / "policies" / "run7000-stage1.ckpt")
    hot = load_bundle(folder / "policies" / "run7000-stage1-temp3.ckpt")
    np.testing.assert_allclose(
        np.asarray(hot.policy_params["network"]["params"]["log_std"]),
        np.asarray(base.policy_params["network"]["params"]["log_std"]) + np.log(3.0),
        rtol=1e-5,
    )
    favoured = load_bundle(folder / "policies" / "run7000-stage1-favour0.5.ckpt").policy
    assert favoured.kind == "gaussian-mlp-mix" and set(np.abs(favoured.favoured_action)) == {1.0}
    assert load_bundle(folder / "policies" / "run7000-stage1-eps0.5.ckpt").policy.epsilon == 0.5
    assert all(np.isfinite(m["value"]) for m in manifest["members"].values())
    for member in manifest["members"].values():  # every member fits, whatever its split
        member["split"] = "fit"
    (folder / "zoo.json").write_text(json.dumps(manifest))
    gate = tmp_path / "gate.ckpt"
    fitted = cli("fit", "--suite", reacher, "--zoo", folder, "--out", gate)
    assert fitted.exit_code == 0, fitted.output
    assert load_bundle(gate).predictor.config()["fingerprint_kind"] == "moments"
    gated = cli(
        "assess",
        folder / "policies" / "run7000-stage1-favour0.5.ckpt",
        "--suite",
        reacher,  # pins no predictor
        "--predictor",
        gate,
    )
    assert gated.exit_code == 1 and "FAIL" in gated.stdout  # an in-sample calibration certifies nothing
