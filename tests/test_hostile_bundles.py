"""Candidate bundles built to break the loader (a hostile pull request): metadata whose content
hash is correct but whose contents are not what a network is. Each is refused as bad input, a
one-line exit 2 naming the file and field, before any array is read where the claim alone is
enough; never a traceback, an exit 3 or memory beyond the bundle limit."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE

BREAKOUT_A2C = GRIDWORLD.parent / "minatar" / "breakout-a2c.ckpt"
BREAKOUT_SUITE = GRIDWORLD_SUITE.parent / "breakout.yaml"


def edited(tmp_path, source, change, name="candidate.ckpt", rehash=True):
    """A copy of `source` whose metadata JSON `change` edits (in place, or by returning the raw
    text), its content hash recomputed so that only the edit is wrong."""
    target = tmp_path / name
    shutil.copytree(source, target)
    item = target / "metadata" / "metadata"
    data = json.loads(item.read_text())
    text = change(data)
    if text is None:
        if rehash:
            data["content_sha256"] = _hash(data)
        text = json.dumps(data)
    item.write_text(text)
    return target


def _hash(data):
    import hashlib

    body = {key: value for key, value in data.items() if key != "content_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def nested(depth):
    value: object = 1
    for _ in range(depth):
        value = [value]
    return value


def set_config(key, value):
    def change(data):
        data["policy"]["config"][key] = value

    return change


def refused(result, field, words=""):
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert "Traceback" not in result.output and "rerun with --debug" not in result.stderr, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert "candidate.ckpt" in line and field in line and words in line, line
    assert len(line) < 400, len(line)  # the candidate cannot fill the log
    return line


@pytest.mark.parametrize(
    "change, field, words",
    [
        (set_config("cols", [[4], [4]]), "metadata.policy.config.cols", "must be an integer"),  # unhashable too
        (set_config("kind", "categorical-mlp"), "metadata.policy.config", "may not set 'kind'"),
        (lambda d: d["policy"].update(kind="k" * 100_000), "metadata.policy.kind", "pattern"),
        (lambda d: d.setdefault("training", {}).update(x=nested(900)), "metadata", "deeper than 64"),
        (lambda d: '{"a":' * 100_000 + "1" + "}" * 100_000, "metadata", "deeper than 64"),
        (lambda d: d["arrays"]["policy/table"].update(shape=[10**18]), "metadata.arrays.policy/table.shape.0", "less"),
        # axes whose product wraps round in int64 (to 2**63 here, negative in int64) still count in full
        (lambda d: d["arrays"]["policy/table"].update(shape=[2**21] * 3), "metadata.arrays", "at most 256 MiB"),
        # a record of no item would be restored and compared with nothing, and count towards no limit
        (lambda d: d["arrays"].update({"junk/x": d["arrays"]["policy/table"]}), "metadata.arrays", "none of the items"),
        (lambda d: d["arrays"]["policy/table"].update(dtype="<c8"), "metadata.arrays.policy/table.dtype", "complex"),
        (lambda d: d["arrays"]["policy/table"].update(shape=[2, 4, 5]), "policy/table", "where its metadata lists"),
        # the action count the config claims: the environment's is 4, and a one-hot fingerprint of
        # 2^31 - 1 actions would allocate gigabytes per state
        (set_config("num_actions", 5), "policy", "action distribution of shape [5] per state"),
        (set_config("num_actions", 2**31 - 1), "policy", "action distribution of shape [2147483647] per state"),
        (set_config("num_actions", 4.5), "metadata.policy.config.num_actions", "must be an integer, not 4.5"),
    ],
)
def test_a_hostile_gridworld_candidate_is_bad_input(cli, tmp_path, change, field, words):
    candidate = edited(tmp_path, GRIDWORLD / "risky.ckpt", change)
    refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), field, words)


def test_a_plugin_kind_the_candidate_names_is_not_advertised_for_installation(cli, tmp_path):
    """The bundle picks the plugin's name: the error names it, but never asks to install it."""
    candidate = edited(tmp_path, GRIDWORLD / "risky.ckpt", lambda d: d["policy"].update(kind="evil-kinds/net"))
    line = refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), "metadata.policy.kind", "evil-kinds/net")
    assert "pip" not in line, line


@pytest.mark.parametrize("layers", [5, 10**9])
def test_a_network_config_its_arrays_do_not_fit_is_bad_input(cli, tmp_path, layers):
    """Breakout's categorical MLP told it has more layers than its arrays hold: flax raises while
    the policy is traced (ScopeParamShapeError), which is a layout the kind does not take."""
    candidate = edited(tmp_path, BREAKOUT_A2C, set_config("layers", layers))
    refused(cli("assess", candidate, "--suite", BREAKOUT_SUITE), "policy", "or config do not fit policy kind")


def _suite_with(tmp_path, edit):
    import yaml

    data = yaml.safe_load(GRIDWORLD_SUITE.read_text())
    edit(data)
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _assessment_states(data, value):
    data["assessment"]["start_states"] = value


@pytest.mark.parametrize(
    "edit, field, words",
    [
        (lambda d: d["gate"].update(threshold=float("nan")), "gate.threshold", "finite"),
        (lambda d: d["gate"].update(threshold=float("-inf")), "gate.threshold", "finite"),
        (lambda d: d["gate"].update(baseline_margin=float("inf")), "gate.baseline_margin", "finite"),
        (lambda d: _assessment_states(d, "empty.npz"), "assessment.start_states", "k = 0"),
    ],
)
def test_a_suite_that_would_pass_anything_is_bad_input(cli, tmp_path, edit, field, words):
    """Suites are trusted, but a typo must not become a gate that passes every candidate: a NaN or
    infinite threshold or margin, or a start-state file of no states."""
    import numpy as np

    np.savez(tmp_path / "empty.npz", grid=np.zeros((0, 4, 4)))
    result = cli("suite", "validate", _suite_with(tmp_path, edit))
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert field in result.stderr and words in result.stderr, result.stderr


def test_an_infinite_threshold_on_the_command_line_is_bad_input(cli):
    result = cli("assess", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--threshold", "-inf")
    assert result.exit_code == 2 and "finite" in result.stderr, result.output


def _saved(tmp_path, policy, params, name="candidate.ckpt", env_source=GRIDWORLD / "risky.ckpt"):
    """A bundle of `policy` and `params` for the environment `env_source` was made for."""
    from evagate.bundle import load_bundle, make_metadata, save_bundle
    from evagate.envs.base import ActionSpace

    source = load_bundle(env_source).metadata
    metadata = make_metadata(
        bundle_kind="policy",
        env=source.env,
        observation_shape=tuple(source.observation_shape),
        action_space=ActionSpace.from_json(source.action_space),
        policy=policy,
        policy_params=params,
    )
    return save_bundle(tmp_path / name, metadata, policy_params=params)


def test_a_policy_whose_actions_the_environment_cannot_take_is_bad_input(cli, tmp_path):
    """A gridworld table of floats: its actions are not the environment's integers."""
    import numpy as np

    from evagate.bundle import load_bundle

    risky = load_bundle(GRIDWORLD / "risky.ckpt")
    table = np.asarray(risky.policy_params["table"], np.float32)
    candidate = _saved(tmp_path, risky.policy, {"table": table})
    refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), "policy", "acts with float32 of shape []")


def test_a_network_for_other_observations_is_bad_input(cli, tmp_path):
    """Breakout's MLP configured for 4-feature observations reads a [10, 10, 4] frame as a batch
    of 100 and acts with a [10, 10] array of actions."""
    import jax

    from evagate.nets.policy import CategoricalMLPPolicy

    policy = CategoricalMLPPolicy(observation_shape=(4,), num_actions=3)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    candidate = _saved(tmp_path, policy, params, env_source=BREAKOUT_A2C)
    refused(cli("assess", candidate, "--suite", BREAKOUT_SUITE), "policy", "acts with int32 of shape [10, 10]")


def test_a_policy_with_nan_weights_is_bad_input(cli, tmp_path):
    import jax
    import numpy as np

    from evagate.bundle import load_bundle

    a2c = load_bundle(BREAKOUT_A2C)
    params = jax.tree_util.tree_map(np.array, a2c.policy_params)
    params["params"]["Dense_0"]["kernel"][0, 0] = np.nan
    candidate = _saved(tmp_path, a2c.policy, params, env_source=BREAKOUT_A2C)
    refused(cli("assess", candidate, "--suite", BREAKOUT_SUITE), "policy['params']['Dense_0']['kernel']", "NaN")


def test_an_item_holding_a_list_is_bad_input(cli, tmp_path):
    """orbax restores a list as readily as a dict: the table as two ragged rows, each listed."""
    import numpy as np
    import orbax.checkpoint as ocp

    from evagate.bundle import _array_record, load_bundle, save_orbax_atomic

    risky = load_bundle(GRIDWORLD / "risky.ckpt")
    rows = [np.zeros(2, np.int32), np.zeros(3, np.int32)]
    arrays = {f"policy/table/[{i}]": _array_record(row) for i, row in enumerate(rows)}
    metadata = risky.metadata.model_copy(update={"arrays": arrays, "content_sha256": ""})
    from evagate.bundle import content_sha256

    metadata = metadata.model_copy(update={"content_sha256": content_sha256(metadata)})
    save_orbax_atomic(
        tmp_path / "candidate.ckpt",
        ocp.args.Composite(
            metadata=ocp.args.JsonSave(metadata.model_dump(mode="json")),
            policy=ocp.args.StandardSave({"table": rows}),
        ),
    )
    refused(cli("assess", tmp_path / "candidate.ckpt", "--suite", GRIDWORLD_SUITE), "policy/table", "holds a list")


def test_an_item_larger_than_its_arrays_is_refused_before_orbax_reads_it(cli, tmp_path):
    """orbax parses an item's own metadata whole: a file beyond the arrays' listed bytes (a
    sparse 17 MiB one here, no disk used) is refused before it is read."""
    candidate = edited(tmp_path, GRIDWORLD / "risky.ckpt", lambda d: None)
    with open(candidate / "policy" / "_METADATA", "r+b") as padded:
        padded.truncate(17 * 1024 * 1024)
    refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), "policy", "bundle's policy item")


# --- finite weights whose outputs overflow: the policy's action is undefined in some states ------


def _breakout_overflowing_in_some_states(tmp_path):
    """Breakout's A2C policy, edited so that its logits are [inf, -inf, x] (a NaN softmax) wherever
    hidden unit 16 of its second actor layer is active: silent at every start state of the suite,
    active at about 5% of the steps of its episodes. Every weight stays finite."""
    import jax
    import numpy as np

    from evagate.bundle import load_bundle

    a2c = load_bundle(BREAKOUT_A2C)
    params = jax.tree_util.tree_map(np.array, a2c.policy_params)
    layers = params["params"]
    layers["Dense_2"]["kernel"][:, 16] *= 1e30
    layers["Dense_4"]["kernel"][16, :] = [1e10, -1e10, 0.0]
    return _saved(tmp_path, a2c.policy, params, env_source=BREAKOUT_A2C)


def test_a_policy_whose_distribution_overflows_in_some_states_is_not_assessed_on_made_up_actions(cli, tmp_path):
    """Sampling picks an action from NaN logits too (here always action 0): judged on those
    actions, which it never chose, this policy would PASS."""
    candidate = _breakout_overflowing_in_some_states(tmp_path)
    result = cli("assess", candidate, "--suite", BREAKOUT_SUITE)
    assert result.exit_code == 3, (result.exit_code, result.output)
    line = result.stderr.strip().splitlines()[-1]
    assert "candidate.ckpt" in line and "assessment returns are NaN or infinite in" in line, line
    assert "action distribution" in line and "Traceback" not in result.output, line


def _cartpole_overflowing_off_centre(tmp_path):
    """A deterministic two-layer CartPole policy that pushes towards where the pole leans (logit 1
    = theta + theta_dot / 2, logit 0 = 0) while the cart is within 0.2 of the centre. Beyond it
    logit 0 is 1.7e9 * 1e30 * x - 1.7e9 * 1e30 * x = inf - inf = NaN, and argmax still acts."""
    import numpy as np

    from evagate.bundle import from_params

    first = np.zeros((4, 3), np.float32)
    first[0, 0], first[0, 1] = 1e30, -1e30  # +-1e30 x
    first[2, 2], first[3, 2] = 1.0, 0.5  # theta + theta_dot / 2
    second = np.zeros((3, 2), np.float32)
    second[0, 0] = second[1, 0] = 1.7e9  # overflows once |x| > 0.2
    second[2, 1] = 1.0
    params = {
        "layers": {
            "0": {"w": first, "b": np.zeros(3, np.float32)},
            "1": {"w": second, "b": np.zeros(2, np.float32)},
        }
    }
    config = {
        "observation_shape": [4],
        "sizes": [3, 2],
        "activations": ["identity", "identity"],
        "output": "logits",
        "deterministic": True,
    }
    out = tmp_path / "candidate.ckpt"
    from_params("layered-categorical", config, params, env="gymnax:CartPole-v1", out=out)
    return out


def test_an_undefined_action_on_the_real_system_is_no_monte_carlo_truth(cli, tmp_path):
    """The host-side (gymnasium) rollouts check each action as the jitted ones do: a deterministic
    policy's argmax of NaN logits is an action it never chose, and its one-hot distribution is NaN."""
    import jax.numpy as jnp

    from evagate.bundle import load_bundle
    from evagate.nets.kinds import action_fingerprint

    candidate = _cartpole_overflowing_off_centre(tmp_path)
    loaded = load_bundle(candidate)
    probs = action_fingerprint(loaded.policy, loaded.policy_params, jnp.asarray([[0.1, 0, 0.05, 0], [0.3, 0, 0.05, 0]]))
    assert probs.tolist()[0] == [0.0, 1.0] and all(p != p for p in probs.tolist()[1]), probs  # NaN off centre
    real = GRIDWORLD_SUITE.parent / "cartpole-real.yaml"
    result = cli("verify", candidate, "--suite", real, "--episodes", "16")
    assert result.exit_code == 3, (result.exit_code, result.output)
    line = result.stderr.strip().splitlines()[-1]
    assert "candidate.ckpt" in line and "deployment returns are NaN or infinite in" in line, line


def test_an_onnx_gaussians_spread_is_checked_on_load_as_on_import(cli, tmp_path):
    """`import onnx --log-std` refuses values outside [-20, 20]; a hand-edited bundle's config is
    held to the same range, and a string is not a number."""
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.full((3, 1), 0.1, np.float32), "W")
    nodes = [helper.make_node("MatMul", ["obs", "W"], ["m"]), helper.make_node("Tanh", ["m"], ["out"])]
    graph = helper.make_graph(
        nodes,
        "pendulum",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 1])],
        [w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    (tmp_path / "pendulum.onnx").write_bytes(model.SerializeToString())
    source = tmp_path / "source.ckpt"
    made = cli(
        "import", "onnx", tmp_path / "pendulum.onnx", "--env", "gymnasium:Pendulum-v1", "--output", "mean",
        "--log-std", "0", "--keep-graph", "--out", source,
    )  # fmt: skip
    assert made.exit_code == 0 and "onnx-gaussian" in made.stdout, made.output
    for value in (["nan"], [100.0], ["0.5"]):
        candidate = edited(
            tmp_path, source, set_config("log_std", value), name=f"c{len(list(tmp_path.iterdir()))}.ckpt"
        )
        result = cli("inspect", "--sha256", candidate)  # loads the bundle, as every gate command does
        assert result.exit_code == 2, (value, result.output)
        line = result.stderr.strip().splitlines()[-1]
        assert "metadata.policy.config.log_std" in line and "[-20, 20]" in line, line


def test_a_plugin_kind_that_raises_while_traced_is_one_line_naming_the_candidate(cli, tmp_path, monkeypatch):
    """A plugin's own bug (here a RuntimeError as its action is traced) is a runtime failure of
    that kind: exit 3 naming the bundle and its kind, not an unattributed exception."""
    import importlib.metadata
    from dataclasses import dataclass

    import jax.numpy as jnp

    from evagate.bundle import make_metadata, save_bundle
    from evagate.envs.base import ActionSpace

    @dataclass(frozen=True)
    class Broken:
        kind: str = "broken-plugin/raises"

        def config(self):
            return {}

        def init(self, key):
            return {"w": jnp.zeros(2)}

        def action(self, params, obs, key):
            raise RuntimeError("the plugin's own bug")

    class Entry:
        name, value = "broken-plugin/raises", "broken_plugin:Broken"

        def load(self):
            return Broken

    real = importlib.metadata.entry_points
    monkeypatch.setattr(
        importlib.metadata,
        "entry_points",
        lambda **kw: [Entry()] if kw.get("group") == "evagate.policy_kinds" else real(**kw),
    )
    source = load_bundle_metadata(GRIDWORLD / "risky.ckpt")
    params = {"w": np.zeros(2, np.float32)}
    metadata = make_metadata(
        bundle_kind="policy",
        env=source.env,
        observation_shape=tuple(source.observation_shape),
        action_space=ActionSpace.from_json(source.action_space),
        policy=Broken(),
        policy_params=params,
    )
    save_bundle(tmp_path / "candidate.ckpt", metadata, policy_params=params)
    result = cli("assess", tmp_path / "candidate.ckpt", "--suite", GRIDWORLD_SUITE)
    assert result.exit_code == 3, result.output
    line = result.stderr.strip().splitlines()[-1]
    assert "candidate.ckpt: metadata.policy.kind: plugin policy kind 'broken-plugin/raises' raised RuntimeError" in line
    assert "the plugin's own bug" in line and "rerun with --debug" not in line, line


def load_bundle_metadata(path):
    from evagate.bundle import load_bundle

    return load_bundle(path).metadata
