"""Policies trained elsewhere, gated: ONNX graphs (a dense chain converted to a native kind, any other
graph run by onnxruntime), safetensors weights, a user-defined kind from an entry point, and
`evagate.bundle.from_params`. Expected outputs are computed independently: by onnxruntime, by a
numpy forward pass written here, and by Stable-Baselines3 itself (`tests/assets/sb3_cartpole`)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper, numpy_helper
from safetensors.numpy import load_file, save_file

from conftest import ASSETS, ROOT
from evagate.api import suite_context
from evagate.bundle import from_params, load_bundle
from evagate.errors import InputError
from evagate.evaluation.measure import measure_deployment

SB3 = ASSETS / "sb3_cartpole"
CNN_PLUGIN = ASSETS / "cnn_policy_plugin"
BREAKOUT_GATE = ROOT / "suites" / "breakout-designed.yaml"
CARTPOLE_REAL = ROOT / "suites" / "cartpole-real.yaml"


def dense_graph(path: Path, sizes: list[int], seed: int, residual: bool = False, softmax: bool = False) -> list:
    """An ONNX policy: Gemm (transB) + Tanh, then MatMul + Add; `residual` adds x + x * x after the
    first layer (not a dense chain). Returns the weights `[(w [in, out], b)]`."""
    rng = np.random.default_rng(seed)
    layers = [
        (rng.normal(0, 0.5, (n_in, n_out)).astype(np.float32), rng.normal(0, 0.1, n_out).astype(np.float32))
        for n_in, n_out in zip(sizes, sizes[1:], strict=False)
    ]
    inits, nodes, current = [], [], "obs"
    for i, (w, b) in enumerate(layers):
        last = i == len(layers) - 1
        if i == 0:
            inits += [numpy_helper.from_array(w.T.copy(), f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
            nodes.append(helper.make_node("Gemm", [current, f"w{i}", f"b{i}"], [f"h{i}"], transB=1))
        else:
            inits += [numpy_helper.from_array(w, f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
            nodes += [
                helper.make_node("MatMul", [current, f"w{i}"], [f"m{i}"]),
                helper.make_node("Add", [f"m{i}", f"b{i}"], [f"h{i}"]),
            ]
        current = f"h{i}"
        if not last:
            nodes.append(helper.make_node("Tanh", [current], [f"a{i}"]))
            current = f"a{i}"
            if residual and i == 0:
                nodes += [
                    helper.make_node("Mul", [current, current], ["square"]),
                    helper.make_node("Add", [current, "square"], ["residual"]),
                ]
                current = "residual"
    if softmax:
        nodes.append(helper.make_node("Softmax", [current], ["probs"], axis=-1))
        current = "probs"
    nodes[-1].output[0] = "out"
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", sizes[0]])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", sizes[-1]])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return layers


def ort(path: Path, obs: np.ndarray) -> np.ndarray:
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {"obs": obs.astype(np.float32)})[0]


def test_a_dense_onnx_chain_becomes_a_native_kind_with_the_graphs_outputs(cli, tmp_path):
    graph = tmp_path / "mlp.onnx"
    dense_graph(graph, [4, 16, 16, 2], seed=0)
    out = tmp_path / "mlp.ckpt"
    made = cli("import", "onnx", graph, "--env", "gymnax:CartPole-v1", "--out", out, "--deterministic")
    assert made.exit_code == 0, made.stderr
    assert "layered-categorical policy (native)" in made.stdout
    bundle = load_bundle(out)
    obs = np.random.default_rng(1).normal(0, 1, (32, 4)).astype(np.float32)
    logits = np.asarray(jax.vmap(lambda o: bundle.policy.logits(bundle.policy_params, o))(obs))
    np.testing.assert_allclose(logits, ort(graph, obs), rtol=1e-5, atol=1e-5)
    actions = jax.vmap(lambda o: bundle.policy.action(bundle.policy_params, o, jax.random.PRNGKey(0)))(obs)
    assert np.array_equal(np.asarray(actions), ort(graph, obs).argmax(axis=1))
    probs = tmp_path / "probs.onnx"
    dense_graph(probs, [4, 8, 2], seed=2, softmax=True)  # a Softmax at the end: the output is probabilities
    assert cli("import", "onnx", probs, "--env", "gymnax:CartPole-v1", "--out", tmp_path / "p.ckpt").exit_code == 0
    p = load_bundle(tmp_path / "p.ckpt")
    assert p.policy.config()["output"] == "logits"  # the Softmax is the kind's own
    np.testing.assert_allclose(
        np.asarray(jax.vmap(lambda o: p.policy.action_probs(p.policy_params, o))(obs)), ort(probs, obs), rtol=1e-5
    )
    # Its outputs are probabilities, so `--output probs` on the host keeps them as such.
    host = cli("import", "onnx", probs, "--env", "gymnax:CartPole-v1", "--output", "probs", "--keep-graph",
               "--out", tmp_path / "host.ckpt")  # fmt: skip
    assert host.exit_code == 0, host.output


@pytest.mark.slow
def test_an_imported_random_mlp_gates_on_breakout_and_fails(cli, tmp_path):
    graph = tmp_path / "breakout.onnx"
    dense_graph(graph, [400, 32, 3], seed=3)
    out = tmp_path / "breakout.ckpt"
    assert cli("import", "onnx", graph, "--env", "gymnax:Breakout-MinAtar", "--out", out).exit_code == 0
    gated = cli("assess", out, "--suite", BREAKOUT_GATE, "--json", tmp_path / "gate.json")
    assert gated.exit_code == 1, gated.stderr  # an untrained network: FAIL
    report = json.loads((tmp_path / "gate.json").read_text())
    assert "threshold" in [c["name"] for c in report["criteria"] if not c["passed"]]


class ResidualPolicy:
    """The residual graph of `dense_graph(..., residual=True)`, written natively in JAX."""

    kind = "test-native-residual"

    def __init__(self, layers):
        self.layers = [(jnp.asarray(w), jnp.asarray(b)) for w, b in layers]

    def action(self, params, obs, key):
        (w0, b0), (w1, b1) = self.layers
        h = jnp.tanh(obs.astype(jnp.float32) @ w0 + b0)
        return jnp.argmax((h + h * h) @ w1 + b1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("suite", "env"),
    [(ROOT / "suites" / "cartpole.yaml", "gymnax:CartPole-v1"), (CARTPOLE_REAL, "gymnasium:CartPole-v1")],
    ids=["gymnax (pure_callback)", "gymnasium (host loop)"],
)
def test_any_other_graph_runs_on_the_host_with_the_native_networks_returns(cli, tmp_path, suite, env):
    graph = tmp_path / "residual.onnx"
    layers = dense_graph(graph, [4, 16, 2], seed=4, residual=True)
    out = tmp_path / "residual.ckpt"
    made = cli("import", "onnx", graph, "--env", env, "--out", out, "--deterministic")
    assert made.exit_code == 0 and "onnx-categorical policy (host (onnxruntime))" in made.stdout, made.output
    bundle = load_bundle(out)
    native = dataclasses.replace(bundle, policy=ResidualPolicy(layers), policy_params={})
    ctx = suite_context(suite)
    key = jax.random.PRNGKey(7)
    imported, reference = measure_deployment(bundle, ctx, key, 16), measure_deployment(native, ctx, key, 16)
    np.testing.assert_allclose(imported.returns, reference.returns, rtol=1e-6)
    assert imported.value > 0
    gated = cli("assess", out, "--suite", suite)  # the gate runs it too (its verdict is the predictor's business)
    assert gated.exit_code in (0, 1), gated.stderr


def numpy_sb3_logits(weights: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Stable-Baselines3's MlpPolicy actor: two tanh layers of 64, then action_net; torch's
    Linear computes x W^T + b."""
    h = obs
    for name in ("mlp_extractor.policy_net.0", "mlp_extractor.policy_net.2"):
        h = np.tanh(h @ weights[f"{name}.weight"].T + weights[f"{name}.bias"])
    return h @ weights["action_net.weight"].T + weights["action_net.bias"]


@pytest.mark.slow
def test_a_stable_baselines3_policy_gates_from_its_onnx_export_and_its_safetensors(cli, tmp_path):
    reference = np.load(SB3 / "reference.npz")
    weights = load_file(SB3 / "sb3-cartpole.safetensors")
    np.testing.assert_allclose(numpy_sb3_logits(weights, reference["obs"]), reference["logits"], rtol=1e-4, atol=1e-4)
    env = ["--env", "gymnasium:CartPole-v1", "--assessment-env", "gymnax:CartPole-v1", "--deterministic"]
    onnx_out, st_out = tmp_path / "sb3-onnx.ckpt", tmp_path / "sb3-st.ckpt"
    assert cli("import", "onnx", SB3 / "sb3-cartpole.onnx", *env, "--out", onnx_out).exit_code == 0
    made = cli(
        "import", "safetensors", SB3 / "sb3-cartpole.safetensors", "--kind", "categorical-mlp", "--layout", "torch",
        *env, "--out", st_out,
    )  # fmt: skip
    assert made.exit_code == 0, made.stderr
    for path in (onnx_out, st_out):
        bundle = load_bundle(path)
        logits = np.asarray(jax.vmap(lambda o, b=bundle: b.policy.logits(b.policy_params, o))(reference["obs"]))
        np.testing.assert_allclose(logits, reference["logits"], rtol=1e-4, atol=1e-4)  # Stable-Baselines3's own
    reports = []
    for path in (onnx_out, st_out):
        gated = cli("assess", path, "--suite", CARTPOLE_REAL, "--json", tmp_path / f"{path.stem}.json")
        assert gated.exit_code in (0, 1), gated.stderr
        reports.append(json.loads((tmp_path / f"{path.stem}.json").read_text()))
    assert reports[0]["estimate"]["j_hat"] == pytest.approx(reports[1]["estimate"]["j_hat"], abs=1e-4)
    truth = cli("verify", st_out, "--suite", CARTPOLE_REAL, "--episodes", "32", "--json", tmp_path / "truth.json")
    assert truth.exit_code == 0, truth.stderr
    # It balances: 500 steps from every start, as it did for Stable-Baselines3 (a discounted 500-step J is 99.3).
    assert float(reference["mean_return"]) == 500.0
    assert json.loads((tmp_path / "truth.json").read_text())["j_mc"] > 95.0
    # The shipped real-system zoo gate does not vouch for it: no calibration policy acts like it
    # (docs/importing.md), so it FAILs on the novelty test alone, its interval well above the threshold.
    zoo_gated = cli("assess", onnx_out, "--suite", ROOT / "suites" / "cartpole-designed-real.yaml")
    assert zoo_gated.exit_code == 1, zoo_gated.output
    assert "FAIL in-distribution" in zoo_gated.stdout and "pass threshold" in zoo_gated.stdout, zoo_gated.stdout


def test_safetensors_in_flax_layout_and_a_gaussian_policy(cli, tmp_path):
    rng = np.random.default_rng(5)
    kernels = {"actor/Dense_0/kernel": rng.normal(size=(4, 8)), "actor/Dense_1/kernel": rng.normal(size=(8, 2))}
    arrays = {**kernels, "actor/Dense_0/bias": rng.normal(size=8), "actor/Dense_1/bias": rng.normal(size=2)}
    arrays["critic/Dense_0/kernel"] = rng.normal(size=(4, 1))  # left out by --prefix
    path = tmp_path / "flax.safetensors"
    save_file({k: np.asarray(v, np.float32) for k, v in arrays.items()}, path)
    out = tmp_path / "flax.ckpt"
    made = cli(
        "import", "safetensors", path, "--kind", "categorical-mlp", "--layout", "flax", "--prefix", "actor/",
        "--activation", "relu", "--env", "gymnax:CartPole-v1", "--out", out,
    )  # fmt: skip
    assert made.exit_code == 0, made.stderr
    bundle = load_bundle(out)
    obs = rng.normal(size=(6, 4)).astype(np.float32)
    h = np.maximum(obs @ arrays["actor/Dense_0/kernel"] + arrays["actor/Dense_0/bias"], 0)
    expected = h @ arrays["actor/Dense_1/kernel"] + arrays["actor/Dense_1/bias"]
    got = np.asarray(jax.vmap(lambda o: bundle.policy.logits(bundle.policy_params, o))(obs))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_a_user_defined_kind_from_an_entry_point_gates_and_names_its_package_when_missing(cli, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(CNN_PLUGIN))  # as if `pip install demo-cnn-policy`
    from demo_cnn_policy import MinAtarCNN

    policy = MinAtarCNN(observation_shape=(10, 10, 4), num_actions=3)
    params = jax.tree_util.tree_map(np.asarray, policy.init(jax.random.PRNGKey(11)))
    out = tmp_path / "cnn.ckpt"
    bundle = from_params(policy.kind, policy.config(), params, env="gymnax:Breakout-MinAtar", out=out)
    assert bundle.policy.kind == "demo-cnn-policy/minatar-cnn"
    gated = cli("assess", out, "--suite", BREAKOUT_GATE)
    assert gated.exit_code == 1 and "FAIL threshold" in gated.stdout, gated.output  # an untrained CNN
    monkeypatch.syspath_prepend(str(tmp_path))  # the plugin's path is still first: take it away
    import sys

    sys.path.remove(str(CNN_PLUGIN))
    missing = cli("assess", out, "--suite", BREAKOUT_GATE)
    assert missing.exit_code == 2
    assert "policy kind 'demo-cnn-policy/minatar-cnn' is not installed" in missing.stderr
    assert "it names the package 'demo-cnn-policy'" in missing.stderr  # no command to run: the bundle chose the name


def cartpole_graph(nodes: list, initializers: list, outputs: tuple[str, ...] = ("out",), width: int = 2):
    """An opset-17 model of `nodes` from `obs [N, 4]` to each of `outputs` `[N, width]`."""
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", width]) for name in outputs],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def custom_op_graph(path: Path) -> None:
    node = helper.make_node("Evil", ["obs"], ["out"], domain="com.example")
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 2])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.example", 1)])
    onnx.save(model, path)


def external_data_graph(path: Path) -> None:
    dense_graph(path, [4, 2], seed=6)
    model = onnx.load(path)
    tensor = model.graph.initializer[0]
    tensor.data_location = TensorProto.EXTERNAL
    entry = tensor.external_data.add()
    entry.key, entry.value = "location", "../../etc/passwd"
    tensor.ClearField("raw_data")
    tensor.ClearField("float_data")
    path.write_bytes(model.SerializeToString())


def test_every_malformed_import_is_bad_input(cli, tmp_path):
    cases = []
    custom_op_graph(tmp_path / "custom.onnx")
    cases.append((["onnx", tmp_path / "custom.onnx"], "not a standard ONNX operator"))
    external_data_graph(tmp_path / "external.onnx")
    cases.append((["onnx", tmp_path / "external.onnx"], "external data"))
    (tmp_path / "text.onnx").write_text("not a model")
    cases.append((["onnx", tmp_path / "text.onnx"], "is not an ONNX model"))
    dense_graph(tmp_path / "wide.onnx", [5, 2], seed=7)  # 5 inputs for CartPole's 4
    cases.append((["onnx", tmp_path / "wide.onnx"], "maps 5 inputs to 2 outputs"))
    cases.append((["onnx", tmp_path / "wide.onnx", "--output", "mean"], "does not fit"))
    st = ["safetensors", SB3 / "sb3-cartpole.safetensors", "--layout", "torch"]
    cases.append(([*st, "--kind", "gaussian-mlp"], "does not fit gymnax:CartPole-v1's discrete actions"))
    cases.append(([*st, "--kind", "categorical-mlp", "--activation", "swish"], "is not one of"))
    cases.append(([*st[:2], "--kind", "categorical-mlp", "--layout", "keras"], "is not a layout"))
    truncated = tmp_path / "cut.safetensors"
    truncated.write_bytes((SB3 / "sb3-cartpole.safetensors").read_bytes()[:100])
    cases.append(
        (["safetensors", truncated, "--kind", "categorical-mlp", "--layout", "torch"], "not a safetensors file")
    )
    cases.append((["onnx", tmp_path / "missing.onnx"], "no such file"))
    (tmp_path / "folder.onnx").mkdir()
    cases.append((["onnx", tmp_path / "folder.onnx"], "is a folder, not an ONNX file"))
    dense_graph(tmp_path / "ok.onnx", [4, 2], seed=7)
    cases.append((["onnx", tmp_path / "ok.onnx", "--assessment-env", "gymnax:Breakout-MinAtar"], "--assessment-env"))
    cases.append(
        (
            ["onnx", tmp_path / "ok.onnx", "--output", "mean", "--log-std", "1e308"],
            "in [-20, 20]",
        )
    )
    nan_weights = tmp_path / "nan.safetensors"
    arrays = load_file(SB3 / "sb3-cartpole.safetensors")
    first = sorted(name for name in arrays if name.endswith("bias"))[0]
    save_file({**arrays, first: np.full_like(arrays[first], np.nan)}, nan_weights)
    cases.append(
        (["safetensors", nan_weights, "--kind", "categorical-mlp", "--layout", "torch"], "holds NaN or infinite values")
    )
    rng = np.random.default_rng(9)
    chain = {"input": (4, 4), "hidden": (4, 4), "output": (2, 4)}
    torch_st = ["--kind", "categorical-mlp", "--layout", "torch"]
    # Names without numbers: alphabetical order (hidden, input, output) is not the network's, and its
    # shapes chain all the same.
    named = {f"{name}.weight": rng.normal(size=shape).astype(np.float32) for name, shape in chain.items()}
    save_file(named, tmp_path / "named.safetensors")
    cases.append((["safetensors", tmp_path / "named.safetensors", *torch_st], "carry no number"))
    twice = {
        f"{name}.weight": named[f"{old}.weight"] for name, old in (("a1", "input"), ("b1", "hidden"), ("c2", "output"))
    }
    save_file(twice, tmp_path / "twice.safetensors")
    cases.append((["safetensors", tmp_path / "twice.safetensors", *torch_st], "carry the same numbers"))
    numbered = {f"{i}.weight": named[f"{name}.weight"] for i, name in enumerate(chain)}
    save_file({**numbered, "0.bias": np.arange(4, dtype=np.int8)}, tmp_path / "int8.safetensors")
    cases.append((["safetensors", tmp_path / "int8.safetensors", *torch_st], "holds int8 values"))
    save_file({**numbered, "1.bias": np.full(4, 1e39)}, tmp_path / "huge.safetensors")  # float64: inf as float32
    cases.append((["safetensors", tmp_path / "huge.safetensors", *torch_st], "holds NaN or infinite values"))
    model = cartpole_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["out"]), helper.make_node("Neg", ["out"], ["neg"])],
        [numpy_helper.from_array(rng.normal(size=(4, 2)).astype(np.float32), "w")],
        outputs=("neg", "out"),
    )
    onnx.save(model, tmp_path / "two.onnx")  # which of -y and y acts would be a guess
    cases.append((["onnx", tmp_path / "two.onnx"], "must give one output, not 2"))
    nan_graph = cartpole_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["out"])],
        [numpy_helper.from_array(np.full((4, 2), np.nan, np.float32), "w")],
    )
    onnx.save(nan_graph, tmp_path / "nan.onnx")  # named as the source, not as the bundle to be written
    cases.append((["onnx", tmp_path / "nan.onnx"], "nan.onnx: graph.initializer: layer 0's weights"))
    for keep in ([], ["--keep-graph"]):  # logits (negative) called probabilities, native and on the host
        cases.append((["onnx", tmp_path / "ok.onnx", "--output", "probs", *keep], "outputs are not probabilities"))
    os.mkfifo(tmp_path / "pipe.safetensors")  # read_bytes() would wait for a writer forever
    cases.append((["safetensors", tmp_path / "pipe.safetensors", *torch_st], "is not a regular file"))
    for args, message in cases:
        result = cli("import", *args, "--env", "gymnax:CartPole-v1", "--out", tmp_path / "out.ckpt")
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, (args, result.stderr)
    assert not (tmp_path / "out.ckpt").exists()
    gaussian = {"0.weight": rng.normal(size=(1, 3)).astype(np.float32), "0.bias": np.zeros(1, np.float32)}
    for log_std in (1e6, -1e6):  # a standard deviation of exp(1e6) = inf, or 0
        save_file({**gaussian, "log_std": np.full(1, log_std, np.float32)}, tmp_path / "std.safetensors")
        result = cli(
            "import", "safetensors", tmp_path / "std.safetensors", "--kind", "gaussian-mlp", "--layout", "torch",
            "--env", "gymnasium:Pendulum-v1", "--out", tmp_path / "out.ckpt",
        )  # fmt: skip
        assert result.exit_code == 2 and "log standard deviations in [-20, 20]" in result.stderr, result.output


def test_an_elu_of_another_alpha_runs_on_the_host_as_written(cli, tmp_path):
    """The native `elu` is alpha 1: a graph with Elu(alpha=2) keeps its own activation (onnxruntime's
    output), never the native one's."""
    rng = np.random.default_rng(3)
    w0, b0 = rng.normal(0, 1, (4, 8)).astype(np.float32), rng.normal(0, 1, 8).astype(np.float32)
    w1, b1 = rng.normal(0, 1, (8, 2)).astype(np.float32), np.zeros(2, np.float32)
    for alpha, native in ((1.0, True), (2.0, False)):
        model = cartpole_graph(
            [
                helper.make_node("Gemm", ["obs", "w0", "b0"], ["h0"]),
                helper.make_node("Elu", ["h0"], ["a0"], alpha=alpha),
                helper.make_node("Gemm", ["a0", "w1", "b1"], ["out"]),
            ],
            [numpy_helper.from_array(a, n) for a, n in ((w0, "w0"), (b0, "b0"), (w1, "w1"), (b1, "b1"))],
        )
        path = tmp_path / f"elu{alpha:g}.onnx"
        onnx.save(model, path)
        out = tmp_path / f"elu{alpha:g}.ckpt"
        made = cli("import", "onnx", path, "--env", "gymnax:CartPole-v1", "--out", out)
        assert made.exit_code == 0 and ("(native)" in made.stdout) == native, made.output
        bundle = load_bundle(out)
        obs = rng.normal(0, 2, (64, 4)).astype(np.float32)  # negative pre-activations, where alpha acts
        probs = np.asarray(jax.vmap(lambda o: bundle.policy.action_probs(bundle.policy_params, o))(obs))
        logits = ort(path, obs)
        expected = np.exp(logits - logits.max(axis=1, keepdims=True))
        np.testing.assert_allclose(probs, expected / expected.sum(axis=1, keepdims=True), rtol=1e-4, atol=1e-5)


def test_from_params_builds_a_bundle_in_one_call_and_refuses_a_wrong_layout(tmp_path):
    config = {"observation_shape": [4], "sizes": [8, 2], "activations": ["relu", "identity"]}
    rng = np.random.default_rng(8)
    params = {
        "layers": {
            "0": {"w": rng.normal(size=(4, 8)), "b": np.zeros(8)},
            "1": {"w": rng.normal(size=(8, 2)), "b": np.zeros(2)},
        }
    }
    bundle = from_params("layered-categorical", config, params, env="gymnax:CartPole-v1", out=tmp_path / "a.ckpt")
    assert load_bundle(tmp_path / "a.ckpt").sha256 == bundle.sha256 and bundle.metadata.bundle_kind == "policy"
    wrong = {"layers": {"0": {"w": rng.normal(size=(4, 7)), "b": np.zeros(8)}, "1": params["layers"]["1"]}}
    with pytest.raises(InputError, match=r"array policy/layers/0/w is shaped \(4, 7\)"):
        from_params("layered-categorical", config, wrong, env="gymnax:CartPole-v1", out=tmp_path / "b.ckpt")
    with pytest.raises(InputError, match="reads observations"):
        from_params(
            "layered-categorical",
            {**config, "observation_shape": [5]},
            params,
            env="gymnax:CartPole-v1",
            out=tmp_path / "c.ckpt",
        )
    with pytest.raises(InputError, match="is not installed"):
        from_params("nobody/kind", {}, {}, env="gymnax:CartPole-v1", out=tmp_path / "d.ckpt")
    with pytest.raises(InputError, match="must be a list of integers") as refused:
        from_params(
            "layered-categorical",
            {**config, "observation_shape": [4.5]},
            params,
            env="gymnax:CartPole-v1",
            out=tmp_path / "e.ckpt",
        )
    assert refused.value.field == "config.observation_shape"
    assert not any((tmp_path / name).exists() for name in ("b.ckpt", "c.ckpt", "d.ckpt", "e.ckpt"))
    # numpy's integers are the numbers JSON gives back
    numpy_config = {**config, "observation_shape": np.asarray([4]), "sizes": [np.int64(8), np.int32(2)]}
    numpy_config["observation_shape"] = tuple(numpy_config["observation_shape"])
    same = from_params("layered-categorical", numpy_config, params, env="gymnax:CartPole-v1", out=tmp_path / "f.ckpt")
    assert same.policy == bundle.policy


def test_a_hand_made_onnx_bundle_is_checked_on_load_as_on_import(cli, tmp_path):
    """A candidate bundle is untrusted whoever wrote it: an `onnx-categorical` bundle written without
    `evagate import` (as a hostile pull request could) gets the importer's checks when it is loaded,
    before onnxruntime parses it."""
    from evagate.bundle import make_metadata, save_bundle
    from evagate.envs.registry import make_env
    from evagate.nets.onnx_policy import OnnxCategoricalPolicy

    custom_op_graph(tmp_path / "custom.onnx")
    raw = (tmp_path / "custom.onnx").read_bytes()
    policy = OnnxCategoricalPolicy(
        observation_shape=(4,), actions=2, model_bytes=len(raw), model_sha256=hashlib.sha256(raw).hexdigest()
    )
    env = make_env("gymnax:CartPole-v1")

    def gated(name, policy, params):
        """The hand-made bundle `name` of `policy` and its arrays, gated on CartPole's designed suite."""
        metadata = make_metadata(
            bundle_kind="policy",
            env={"deployment": "gymnax:CartPole-v1", "assessment": "gymnax:CartPole-v1"},
            observation_shape=(4,),
            action_space=env.action_space,
            policy=policy,
            policy_params=params,
        )
        save_bundle(tmp_path / name, metadata, policy_params=params)
        return cli("assess", tmp_path / name, "--suite", ROOT / "suites" / "cartpole-designed.yaml")

    result = gated("hostile.ckpt", policy, {"model": np.frombuffer(raw, np.uint8).copy()})
    assert result.exit_code == 2 and "com.example.Evil, which is not a standard ONNX operator" in result.stderr
    # A valid graph under another graph's hash (the hash names the graph's session) is refused too.
    dense_graph(tmp_path / "valid.onnx", [4, 2], seed=9)
    valid = (tmp_path / "valid.onnx").read_bytes()
    claimed = OnnxCategoricalPolicy(observation_shape=(4,), actions=2, model_bytes=len(valid), model_sha256="0" * 64)
    result = gated("claimed.ckpt", claimed, {"model": np.frombuffer(valid, np.uint8).copy()})
    assert result.exit_code == 2 and "do not have the SHA-256 the config names" in result.stderr
    # Its graph under another array name: the kind's one array is missing.
    result = gated("renamed.ckpt", claimed, {"graph": np.frombuffer(valid, np.uint8).copy()})
    assert result.exit_code == 2 and "has no array 'model'" in result.stderr, result.output


def _cartpole_graph(extra_nodes, extra_initializers=()):
    """A CartPole logits graph `[N, 4] -> [N, 2]` whose logits also add the sum of `big`, which
    `extra_nodes` compute (so the graph needs them)."""
    w = numpy_helper.from_array(np.zeros((4, 2), np.float32), "W")
    nodes = [
        helper.make_node("MatMul", ["obs", "W"], ["mm"]),
        *extra_nodes,
        helper.make_node("ReduceSum", ["big"], ["s"], keepdims=0),
        helper.make_node("Add", ["mm", "s"], ["logits"]),
    ]
    graph = helper.make_graph(
        nodes,
        "cartpole",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 2])],
        [w, *extra_initializers],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


@pytest.mark.parametrize("elements", [1 << 28, None])
def test_a_graph_that_allocates_without_bound_is_refused_before_it_runs(cli, tmp_path, elements):
    """A small graph that makes a 2^28-element tensor (1 GiB) at every step from a constant shape,
    or one whose shape comes from the observation's values at run time: shape inference on one
    observation bounds every tensor (at most 2^22 elements), and a shape it cannot know is refused."""
    zero = helper.make_tensor("v", TensorProto.FLOAT, [1], [0.0])
    if elements is not None:
        shape = numpy_helper.from_array(np.array([elements], np.int64), "big_shape")
        model = _cartpole_graph([helper.make_node("ConstantOfShape", ["big_shape"], ["big"], value=zero)], [shape])
    else:
        nodes = [
            helper.make_node("Cast", ["obs"], ["as_int"], to=TensorProto.INT64),
            helper.make_node("ReduceMax", ["as_int"], ["count"], keepdims=1),
            helper.make_node("Reshape", ["count", "one"], ["flat_count"]),
            helper.make_node("ConstantOfShape", ["flat_count"], ["big"], value=zero),
        ]
        model = _cartpole_graph(nodes, [numpy_helper.from_array(np.array([1], np.int64), "one")])
    onnx.save(model, tmp_path / "bomb.onnx")
    result = cli(
        "import", "onnx", tmp_path / "bomb.onnx", "--env", "gymnax:CartPole-v1", "--out", tmp_path / "bomb.ckpt"
    )
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    words = "268,435,456 elements" if elements else "known only at run time"
    assert words in result.stderr and not (tmp_path / "bomb.ckpt").exists(), result.stderr


def _batch_power_graph():
    """A tensor of N^3 elements for a batch of N: one element at shape inference's one observation."""
    zero = helper.make_tensor("v", TensorProto.FLOAT, [1], [0.0])
    return _cartpole_graph(
        [
            helper.make_node("Shape", ["obs"], ["n"], start=0, end=1),
            helper.make_node("Concat", ["n", "n", "n"], ["cube"], axis=0),
            helper.make_node("ConstantOfShape", ["cube"], ["big"], value=zero),
        ]
    )


def _many_large_nodes_graph():
    """Twenty element-wise nodes on a 2^22-element constant: each tensor is within the per-tensor
    bound, their work together (2^26.3 per observation) is not."""
    size = numpy_helper.from_array(np.array([1 << 22], np.int64), "size")
    nodes = [
        helper.make_node(
            "ConstantOfShape", ["size"], ["t0"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [0.0])
        )
    ]
    nodes += [helper.make_node("Sin", [f"t{i}"], [f"t{i + 1}"]) for i in range(19)]
    nodes.append(helper.make_node("Identity", ["t19"], ["big"]))
    return _cartpole_graph(nodes, [size])


def _many_nodes_graph():
    """10,001 tiny Identity nodes (10,004 in all): more than a policy network has."""
    nodes = [helper.make_node("Identity", ["mm"], ["i0"])]
    nodes += [helper.make_node("Identity", [f"i{i}"], [f"i{i + 1}"]) for i in range(9_999)]
    nodes.append(helper.make_node("Identity", ["i9999"], ["big"]))
    return _cartpole_graph(nodes)


@pytest.mark.parametrize(
    "build, words",
    [
        (_batch_power_graph, "grows faster than the batch"),
        (_many_large_nodes_graph, "multiply-adds per observation"),
        (_many_nodes_graph, "10,004 nodes (at most 10,000)"),
    ],
)
def test_a_graph_whose_work_is_unbounded_at_the_gates_batch_is_refused(cli, tmp_path, build, words):
    """Bounds a one-observation shape inference alone would miss: a tensor that grows faster than
    the batch (the gate runs many observations at once), and a graph whose nodes together would
    take minutes a step."""
    onnx.save(build(), tmp_path / "costly.onnx")
    result = cli(
        "import", "onnx", tmp_path / "costly.onnx", "--env", "gymnax:CartPole-v1", "--out", tmp_path / "costly.ckpt"
    )
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert words in result.stderr and not (tmp_path / "costly.ckpt").exists(), result.stderr


def test_a_products_multiply_adds_count_towards_a_graphs_work():
    """A [1, 4096] x [4096, 4096] product computes 4,096 elements but 2^24 multiply-adds; four of
    them exceed the work bound that their outputs alone would not."""
    from evagate.nets.onnx_policy import GraphRefused, check_tensor_sizes

    w = numpy_helper.from_array(np.zeros((4096, 4096), np.float32), "W")
    up = numpy_helper.from_array(np.zeros((4, 4096), np.float32), "U")
    nodes = [helper.make_node("MatMul", ["obs", "U"], ["h0"])]
    nodes += [helper.make_node("MatMul", [f"h{i}", "W"], [f"h{i + 1}"]) for i in range(4)]
    nodes.append(helper.make_node("ReduceSum", ["h4"], ["big"], axes=None, keepdims=1))
    graph = helper.make_graph(
        nodes,
        "wide",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info("big", TensorProto.FLOAT, ["N", 1])],
        [up, w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    with pytest.raises(GraphRefused, match="multiply-adds"):
        check_tensor_sizes(model, (4,))
    model.graph.node.pop(4)  # three products: within the bound
    model.graph.node[-1].input[0] = "h3"
    check_tensor_sizes(model, (4,))


def test_a_dense_layer_whose_bias_is_a_row_imports_natively_as_its_graph_computes(cli, tmp_path):
    """Gemm's C and an Add's bias may be `[1, out]` (they broadcast over the batch as `[out]`):
    the chain is native and its logits are the graph's, by numpy."""
    rng = np.random.default_rng(4)
    w0, b0 = rng.normal(size=(4, 8)).astype(np.float32), rng.normal(size=(1, 8)).astype(np.float32)
    w1, b1 = rng.normal(size=(8, 2)).astype(np.float32), rng.normal(size=(1, 2)).astype(np.float32)
    model = cartpole_graph(
        [
            helper.make_node("Gemm", ["obs", "w0", "b0"], ["h0"]),
            helper.make_node("Relu", ["h0"], ["a0"]),
            helper.make_node("MatMul", ["a0", "w1"], ["h1"]),
            helper.make_node("Add", ["h1", "b1"], ["out"]),
        ],
        [numpy_helper.from_array(a, n) for a, n in ((w0, "w0"), (b0, "b0"), (w1, "w1"), (b1, "b1"))],
    )
    onnx.save(model, tmp_path / "rows.onnx")
    made = cli("import", "onnx", tmp_path / "rows.onnx", "--env", "gymnax:CartPole-v1", "--out", tmp_path / "rows.ckpt")
    assert made.exit_code == 0 and "(native)" in made.stdout, made.output
    bundle = load_bundle(tmp_path / "rows.ckpt")
    obs = rng.normal(size=(16, 4)).astype(np.float32)
    expected = np.maximum(obs @ w0 + b0, 0) @ w1 + b1
    got = np.asarray(jax.vmap(lambda o: bundle.policy.logits(bundle.policy_params, o))(obs))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("deterministic", [True, False], ids=["argmax", "sampled"])
def test_an_onnx_policys_action_is_undefined_where_its_graph_gives_nan(deterministic, monkeypatch):
    """Logits log(x) (a host-run graph): NaN where the cart is left of centre. One call of the
    graph gives both the action and whether its distribution was defined."""
    from evagate.nets.kinds import defined_action
    from evagate.nets.onnx_policy import OnnxCategoricalPolicy

    w = numpy_helper.from_array(np.array([[1.0, 1.0], [0, 0], [0, 0], [0, 0]], np.float32), "W")
    nodes = [helper.make_node("MatMul", ["obs", "W"], ["x"]), helper.make_node("Log", ["x"], ["out"])]
    raw = cartpole_graph(nodes, [w]).SerializeToString()
    policy = OnnxCategoricalPolicy(
        observation_shape=(4,),
        actions=2,
        model_bytes=len(raw),
        model_sha256=hashlib.sha256(raw).hexdigest(),
        deterministic=deterministic,
    )
    params = {"model": jnp.asarray(np.frombuffer(raw, np.uint8))}
    from evagate.nets import onnx_policy

    calls = []
    run_graph = onnx_policy.run_graph
    monkeypatch.setattr(onnx_policy, "run_graph", lambda *a, **k: calls.append(1) or run_graph(*a, **k))
    act = jax.jit(lambda obs: defined_action(policy, params, obs, jax.random.PRNGKey(0)))
    assert bool(act(jnp.array([0.5, 0.0, 0.0, 0.0]))[1]) and len(calls) == 1, calls
    action, defined = act(jnp.array([-0.5, 0.0, 0.0, 0.0]))
    assert int(action) in (0, 1) and not bool(defined)
    probs = np.asarray(policy.action_probs(params, jnp.array([-0.5, 0.0, 0.0, 0.0])))
    assert np.all(np.isnan(probs)), probs  # the fingerprint shows it too, one-hot or not


def _breakout_chain(path: Path, input_shape: list, flatten: bool, batched: bool = True) -> None:
    """One dense layer 400 -> 3 for Breakout, taking `[N, *input_shape]` (through a Flatten), or
    one observation `input_shape` without a batch axis."""
    w = numpy_helper.from_array(np.random.default_rng(0).normal(size=(400, 3)).astype(np.float32), "W")
    b = numpy_helper.from_array(np.zeros(3, np.float32), "b")
    nodes = [helper.make_node("Flatten", ["obs"], ["flat"])] if flatten else []
    nodes.append(helper.make_node("Gemm", ["flat" if flatten else "obs", "W", "b"], ["out"]))
    graph = helper.make_graph(
        nodes,
        "breakout",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", *input_shape] if batched else input_shape)],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 3] if batched else [3])],
        [w, b],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)


def test_a_graph_that_declares_channels_first_input_is_refused_not_fed_channels_last(cli, tmp_path):
    """A PyTorch export takes [N, 4, 10, 10]; MinAtar's observations are [10, 10, 4]. Flattened as
    they come, the native chain would read every pixel from another place (the same 400 inputs)."""
    _breakout_chain(tmp_path / "cf.onnx", [4, 10, 10], flatten=True)
    for extra in ([], ["--keep-graph"]):
        result = cli(
            "import",
            "onnx",
            tmp_path / "cf.onnx",
            "--env",
            "gymnax:Breakout-MinAtar",
            "--out",
            tmp_path / "cf.ckpt",
            *extra,
        )
        assert result.exit_code == 2, (extra, result.output)
        assert "cf.onnx: graph.input: takes input [N, 4, 10, 10]" in result.stderr, result.stderr
        assert "fed as [N, 10, 10, 4]" in result.stderr and "Transpose" in result.stderr, result.stderr
    # Channels last, or already flat in that order for a dense chain, batched or not: imported.
    _breakout_chain(tmp_path / "cl.onnx", [10, 10, 4], flatten=True)
    _breakout_chain(tmp_path / "flat.onnx", [400], flatten=False)
    _breakout_chain(tmp_path / "one.onnx", [400], flatten=False, batched=False)
    for name in ("cl", "flat", "one"):
        made = cli(
            "import",
            "onnx",
            tmp_path / f"{name}.onnx",
            "--env",
            "gymnax:Breakout-MinAtar",
            "--out",
            tmp_path / f"{name}.ckpt",
        )
        assert made.exit_code == 0 and "(native)" in made.stdout, made.output
