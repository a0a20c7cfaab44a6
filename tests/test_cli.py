"""The CLI end to end on appendix G.1: values, verdicts, exit codes, reports, and bad input."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ASSETS, GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, ROOT, data_files, suite_variant
from evagate.bundle import load_bundle, make_metadata, save_bundle
from evagate.envs.gridworld import DEPLOY_4X4
from evagate.nets.predictor import LinearPredictor
from evagate.paper.gridworld_policies import G1_POLICIES, GRIDWORLD_POLICY, policy_table


def assess(cli, policy, tmp_path, *extra):
    out = tmp_path / "report.json"
    result = cli(
        "assess", GRIDWORLD / policy, "--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR, "--json", out, *extra
    )
    report = json.loads(out.read_text()) if out.exists() else None
    return result, report


def test_safe_eval_passes_with_j_hat_one(cli, tmp_path):
    result, report = assess(cli, "safe-eval.ckpt", tmp_path)
    assert result.exit_code == 0, result.output
    assert report["verdict"] == "PASS" and report["exit_code"] == 0
    assert report["estimate"]["j_hat"] == pytest.approx(1.0, abs=1e-6)  # Eq. 55
    assert [r["mean"] for r in report["assessment"]["returns"]] == [1.0, 1.0, 1.0]
    assert "PASS" in result.stdout


def test_risky_fails_with_j_hat_minus_eight_thirds(cli, tmp_path):
    result, report = assess(cli, "risky.ckpt", tmp_path)
    assert result.exit_code == 1, result.output
    assert report["verdict"] == "FAIL" and report["exit_code"] == 1
    assert report["estimate"]["j_hat"] == pytest.approx(-8 / 3, abs=1e-6)  # Eq. 56
    assert [r["mean"] for r in report["assessment"]["returns"]] == [-10.0, 1.0, 1.0]
    # Refused by its value and because its behaviour is unlike every calibration policy's.
    assert not report["in_distribution"]["ok"]
    assert any("unlike every calibration policy" in reason for reason in report["reasons"])


def test_report_records_what_produced_it(cli, tmp_path):
    _, report = assess(cli, "safe-eval.ckpt", tmp_path, "--seed", "7")
    assert report["provenance"]["seed"] == 7
    assert report["checkpoint"]["sha256"] == load_bundle(GRIDWORLD / "safe-eval.ckpt").sha256
    assert report["predictor"]["sha256"] == load_bundle(PREDICTOR).sha256
    assert len(report["suite"]["sha256"]) == 64
    assert report["provenance"]["jax"] == report["provenance"]["versions"]["jax"]
    # zeta is honest about where it comes from.
    assert report["estimate"]["calibration_policies"] == 3
    assert report["estimate"]["method"] == "in-sample"
    assert report["gate"] == {
        "rule": "point",
        "threshold": 0.0,
        "interval": "lemma-3.2",
        "baseline_margin": 0.0,
        "baseline": None,
    }
    assert set(report) >= {
        "suite",
        "checkpoint",
        "predictor",
        "assessment",
        "estimate",
        "gate",
        "in_distribution",
        "provenance",
        "timings",
        "reasons",
        "notes",
    }


def test_reasons_say_why_it_failed_and_notes_explain_the_point_rules_intervals(cli, tmp_path):
    """`reasons` holds the failed criteria only (none on PASS); the point rule's unbounded intervals
    are explained in `notes`: 3 in-sample policies support no order statistic at 0.96, which needs
    ceil(1 / (1 - 0.96)) - 1 = 24."""
    _, passed = assess(cli, "safe-eval.ckpt", tmp_path)
    assert passed["verdict"] == "PASS" and passed["reasons"] == []
    assert passed["notes"][0].startswith("the point rule decides on J_hat alone")
    assert "the lemma-3.2 interval is unbounded" in passed["notes"][1] and "needs at least 24" in passed["notes"][1]
    result, failed = assess(cli, "risky.ckpt", tmp_path)
    failed_messages = [c["message"] for c in failed["criteria"] if not c["passed"]]
    assert failed["reasons"] == failed_messages and len(failed_messages) == 2
    assert "note: the point rule decides on J_hat alone" in result.stdout
    assert "(the suite's; the point rule does not apply it)" in result.stdout and "(decides)" not in result.stdout


def test_same_seed_same_report(cli, tmp_path):
    _, first = assess(cli, "risky.ckpt", tmp_path)
    _, second = assess(cli, "risky.ckpt", tmp_path)
    for report in (first, second):
        report.pop("timings")
        report["provenance"].pop("created")
    assert first == second


def test_threshold_override_flips_the_verdict(cli, tmp_path):
    assert assess(cli, "safe-eval.ckpt", tmp_path, "--threshold", "0.99")[0].exit_code == 0
    result, report = assess(cli, "safe-eval.ckpt", tmp_path, "--threshold", "1.0")
    assert result.exit_code == 1 and report["verdict"] == "FAIL"  # Eq. 57 is strict: 1 > 1 is false


@pytest.mark.parametrize("policy, truth", [("safe-eval.ckpt", 1.0), ("risky.ckpt", -10.0)])
def test_verify_gives_the_monte_carlo_truth(cli, tmp_path, policy, truth):
    out = tmp_path / "verify.json"
    result = cli(
        "verify",
        GRIDWORLD / policy,
        "--suite",
        GRIDWORLD_SUITE,
        "--predictor",
        PREDICTOR,
        "--episodes",
        "16",
        "--json",
        out,
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["j_mc"] == truth and report["j_mc_se"] == 0.0
    # Three in-sample policies support no order-statistic zeta_hat: the interval is unbounded and covers.
    assert report["covered"] is True
    # The suite's interval is marked for what verify does with it, not as deciding a gate (the suite's
    # point rule applies none).
    assert "(the suite's: 'covers J' checks it)" in result.stdout and "(decides)" not in result.stdout


@pytest.mark.parametrize("policy, code", [("safe-eval.ckpt", 0), ("risky.ckpt", 1)])
def test_verify_fail_on_miss_exits_1_when_the_interval_misses(cli, tmp_path, policy, code):
    """Under the t bound the in-sample zeta is 0: [J_hat, J_hat] covers safe-eval's J = 1, misses risky's -10."""
    suite = suite_variant(tmp_path, GRIDWORLD_SUITE, zeta_bound="student-t")
    result = cli(
        "verify", GRIDWORLD / policy, "--suite", suite, "--predictor", PREDICTOR, "--episodes", "4", "--fail-on-miss"
    )
    assert result.exit_code == code, result.output
    assert ("MISS" in result.stdout) is (code == 1)
    plain = cli("verify", GRIDWORLD / policy, "--suite", suite, "--predictor", PREDICTOR, "--episodes", "4")
    assert plain.exit_code == 0


def test_verify_fail_on_miss_needs_an_interval(cli, tmp_path):
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    result = cli("verify", GRIDWORLD / "risky.ckpt", "--suite", unpinned, "--episodes", "4", "--fail-on-miss")
    assert result.exit_code == 2 and "--fail-on-miss" in result.stderr


def test_fit_gives_equal_thirds_and_matches_the_shipped_predictor(cli, tmp_path):
    out = tmp_path / "pred.ckpt"
    policies = [GRIDWORLD / f"safe-train-{i}.ckpt" for i in (1, 2, 3)]
    result = cli("fit", "--suite", GRIDWORLD_SUITE, "--policies", *policies, "--out", out)
    assert result.exit_code == 0, result.output
    assert "w = (0.333333, 0.333333, 0.333333)" in result.stdout
    fitted, shipped = load_bundle(out), load_bundle(PREDICTOR)
    np.testing.assert_allclose(fitted.predictor_params["w"], [1 / 3] * 3, atol=1e-6)
    np.testing.assert_array_equal(fitted.predictor_params["w"], shipped.predictor_params["w"])
    entries = fitted.metadata.calibration["policies"]
    assert [e["squared_error"] for e in entries] == [0.0, 0.0, 0.0]
    # A second fit to the same path is refused, and the first bundle is untouched.
    again = cli("fit", "--suite", GRIDWORLD_SUITE, "--policies", *policies, "--out", out)
    assert again.exit_code == 2 and "already exists" in again.stderr
    assert load_bundle(out).sha256 == fitted.sha256


def test_inspect_and_schema(cli):
    result = cli("inspect", PREDICTOR, "--json")
    assert result.exit_code == 0
    meta = json.loads(result.stdout)
    assert meta == json.loads((PREDICTOR / "metadata" / "metadata").read_text())  # the whole record
    assert meta["predictor"]["kind"] == "linear" and meta["suite"]["name"] == "gridworld"
    schema = cli("suite", "schema")
    assert schema.exit_code == 0 and json.loads(schema.stdout)["title"] == "Suite"
    valid = cli("suite", "validate", GRIDWORLD_SUITE)
    assert valid.exit_code == 0 and "3 start states" in valid.stdout


def _assert_bad_input(result, *words):
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    for word in words:
        assert str(word) in lines[0], (word, lines[0])


def _gate(cli, checkpoint, suite=GRIDWORLD_SUITE, predictor=PREDICTOR):
    return cli("assess", checkpoint, "--suite", suite, "--predictor", predictor)


@pytest.mark.parametrize(
    "suite, words",
    [
        (ASSETS / "missing.yaml", ["missing.yaml", "no such suite file"]),
        (ASSETS / "malformed.yaml", ["malformed.yaml", "line 5", "malformed YAML"]),
        (ASSETS / "unknown_key.yaml", ["unknown_key.yaml", "assessment.gama"]),
        (ASSETS / "unknown_env.yaml", ["unknown_env.yaml", "deployment.env", "gymnax:Pong-MinAtar"]),
        (ASSETS / "bad_state.yaml", ["bad_state.yaml", "assessment.start_states", "outside the 2x2 grid"]),
        (ASSETS / "other_deployment.yaml", ["safe-eval.ckpt", "metadata.env.deployment", "gridworld:deploy-4x4"]),
    ],
)
def test_bad_suites_exit_2_with_one_line(cli, suite, words):
    _assert_bad_input(_gate(cli, GRIDWORLD / "safe-eval.ckpt", suite=suite), *words)


def test_suite_validate_reports_the_same_errors(cli):
    _assert_bad_input(cli("suite", "validate", ASSETS / "bad_state.yaml"), "assessment.start_states")
    assert cli("suite", "validate", ASSETS / "bad_state.yaml", "--schema-only").exit_code == 0


def test_missing_checkpoint(cli, tmp_path):
    _assert_bad_input(_gate(cli, tmp_path / "nope.ckpt"), "nope.ckpt", "no such checkpoint")


def test_bit_flipped_checkpoint(cli, bundle_copy):
    bundle = bundle_copy("safe-eval.ckpt")
    for path in data_files(bundle, "policy"):
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
    _assert_bad_input(_gate(cli, bundle), "safe-eval.ckpt", "corrupt or truncated")


def test_swapped_arrays_checkpoint(cli, bundle_copy):
    bundle = bundle_copy("safe-eval.ckpt")
    shutil.rmtree(bundle / "policy")
    shutil.copytree(GRIDWORLD / "risky.ckpt" / "policy", bundle / "policy")
    _assert_bad_input(_gate(cli, bundle), "safe-eval.ckpt", "policy/table", "SHA-256")


def test_observation_shape_mismatch(cli, tmp_path):
    table = policy_table(*G1_POLICIES["safe-eval"])
    metadata = make_metadata(
        bundle_kind="policy",
        env={"deployment": DEPLOY_4X4.env_id, "assessment": "gridworld:assess-2x2"},
        observation_shape=(5,),
        action_space=DEPLOY_4X4.action_space,
        policy=GRIDWORLD_POLICY,
        policy_params={"table": table},
    )
    path = save_bundle(tmp_path / "wide.ckpt", metadata, policy_params={"table": table})
    _assert_bad_input(_gate(cli, path), "wide.ckpt", "metadata.observation_shape")


def test_predictor_fitted_for_another_suite(cli, tmp_path):
    other = tmp_path / "two.ckpt"
    fitted = cli(
        "fit",
        "--suite",
        ASSETS / "two_states.yaml",
        "--policies",
        *[GRIDWORLD / f"safe-train-{i}.ckpt" for i in (1, 2, 3)],
        "--out",
        other,
    )
    assert fitted.exit_code == 0, fitted.output
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    _assert_bad_input(
        _gate(cli, GRIDWORLD / "safe-eval.ckpt", suite=unpinned, predictor=other),
        "two.ckpt",
        "metadata.suite",
        "two-states",
    )


def test_policy_given_as_predictor(cli, tmp_path):
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    _assert_bad_input(
        _gate(cli, GRIDWORLD / "safe-eval.ckpt", suite=unpinned, predictor=GRIDWORLD / "risky.ckpt"),
        "risky.ckpt",
        "holds no predictor",
    )


def test_debug_shows_the_traceback(cli, tmp_path):
    result = cli("--debug", "assess", tmp_path / "nope.ckpt", "--suite", GRIDWORLD_SUITE)
    assert result.exit_code == 2 and "Traceback" in result.stderr


def test_nan_prediction_is_a_runtime_error(cli, tmp_path):
    shipped = load_bundle(PREDICTOR)
    params = {"w": np.array([np.nan, 0.0, 0.0], np.float32), "b": np.float32(0.0)}
    meta = shipped.metadata
    metadata = make_metadata(
        bundle_kind="predictor",
        env=meta.env,
        observation_shape=tuple(meta.observation_shape),
        action_space=DEPLOY_4X4.action_space,
        predictor=LinearPredictor(num_states=3),
        predictor_params=params,
        suite=meta.suite,
        calibration=meta.calibration,
    )
    path = save_bundle(tmp_path / "nan.ckpt", metadata, predictor_params=params)
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    result = _gate(cli, GRIDWORLD / "safe-eval.ckpt", suite=unpinned, predictor=path)
    assert result.exit_code == 3 and "NaN" in result.stderr and "nan.ckpt" in result.stderr
    assert "Traceback" not in result.output


def _bare_env() -> dict[str, str]:
    """A CI job's environment: a plain PATH and a wide terminal, with only the tests' XLA flags and
    their compilation cache (conftest.py) carried over."""
    carried = {name: os.environ[name] for name in ("XLA_FLAGS", "EVAGATE_CACHE_DIR") if name in os.environ}
    return {"PATH": "/usr/bin:/bin", "COLUMNS": "200", **carried}


def _evagate(*args):
    return subprocess.run(
        [sys.executable, "-m", "evagate", *map(str, args)], cwd=ROOT, capture_output=True, text=True, env=_bare_env()
    )


@pytest.mark.slow
def test_real_process_exit_codes(tmp_path):
    """One real subprocess per outcome: the exit code is what CI sees."""
    gate = ["--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR]
    assert _evagate("assess", GRIDWORLD / "safe-eval.ckpt", *gate).returncode == 0
    assert _evagate("assess", GRIDWORLD / "risky.ckpt", *gate).returncode == 1
    bundle = tmp_path / "cut.ckpt"
    shutil.copytree(GRIDWORLD / "risky.ckpt", bundle)
    for path in data_files(bundle, "policy"):
        path.write_bytes(path.read_bytes()[:7])
    broken = _evagate("assess", bundle, *gate)
    assert broken.returncode == 2
    # orbax's own logging must not reach the user: one line, naming the file.
    assert broken.stderr.strip().splitlines() == [
        f"evagate: error: {bundle}: corrupt or truncated checkpoint: item 'policy' could not be restored"
    ]


@pytest.mark.slow
def test_a_gate_whose_output_pipe_closes_still_exits_with_its_verdict():
    """`evagate assess ... | head -1`: once the reader has gone, the command's output is dropped and
    its exit code is still the verdict's (0 PASS, 1 FAIL), not an error's."""
    gate = ["--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR]
    for candidate, verdict in (("safe-eval.ckpt", 0), ("risky.ckpt", 1)):
        process = subprocess.Popen(
            [sys.executable, "-m", "evagate", "assess", str(GRIDWORLD / candidate), *map(str, gate)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=_bare_env(),
        )
        process.stdout.close()  # the reader is gone before the first line
        stderr = process.stderr.read().decode()
        assert process.wait() == verdict, (candidate, stderr)
        assert "Error" not in stderr and "Traceback" not in stderr, stderr


def test_train_refuses_a_malformed_beta_sweep(cli, tmp_path):
    for bad, message in (
        ("0,x", "is not a number"),
        ("0,0.1,0", "repeats a value"),
        ("-0.1", "must be a finite number >= 0"),
        ("inf", "must be a finite number >= 0"),
        # both would be written to beta0.123457/: one cell's bundle would replace the other's
        ("0.1234567,0.1234568", "would share one cell's folder beta0.123457/"),
    ):
        result = cli("train", "--suite", GRIDWORLD_SUITE, "--out", tmp_path / "run", "--steps", "1000", "--beta", bad)
        assert result.exit_code == 2 and "--beta" in result.stderr and message in result.stderr
    unbudgeted = cli("train", "--suite", GRIDWORLD_SUITE, "--out", tmp_path / "run")  # no default budget: hours
    assert unbudgeted.exit_code == 2 and "Missing option '--steps'" in unbudgeted.stderr
    assert len(unbudgeted.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


NO_JAX = """
import sys
class NoJax:
    def find_spec(self, name, path=None, target=None):
        if name == "jax" or name.startswith("jax."):
            raise ImportError("the command imported jax")
sys.meta_path.insert(0, NoJax())
from evagate.cli import main
sys.argv = ["evagate", *sys.argv[1:]]
main()
"""


def _without_jax(*args: str) -> subprocess.CompletedProcess:
    """`evagate ARGS` in a subprocess where importing JAX fails."""
    return subprocess.run([sys.executable, "-c", NO_JAX, *args], capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_version_prints_the_packages_version_without_starting_jax():
    """`evagate --version` answers from the one version source, and imports no JAX (a subprocess
    that would fail if it did: jax is made unimportable)."""
    import evagate

    result = _without_jax("--version")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"evagate {evagate.__version__}"


def test_inspect_summarises_a_bundle_without_starting_jax():
    """The summary reads the metadata item alone (a subprocess where importing JAX fails); the
    content hash is printed whole, and it is the hash the shipped suite pins."""
    pinned = re.search(r"sha256: ([0-9a-f]{64})", GRIDWORLD_SUITE.read_text()).group(1)
    result = _without_jax("inspect", str(PREDICTOR))
    assert result.returncode == 0, result.stderr
    assert f"content sha256 {pinned}" in result.stdout
    assert "a predictor bundle" in result.stdout and "3 in-sample policies" in result.stdout
    assert "linear" in result.stdout and "gridworld:deploy-4x4" in result.stdout
    damaged = _without_jax("inspect", str(ROOT / "suites"))
    assert damaged.returncode == 2 and "not an evagate bundle" in damaged.stderr


def test_dash_sends_one_report_alone_to_stdout_and_the_table_to_stderr():
    """`--json -` pipes into `python -m json.tool`; `--junit -` writes the XML there; both at once
    is a usage error naming the options."""
    gate = ["--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR]
    result = _evagate("assess", GRIDWORLD / "safe-eval.ckpt", *gate, "--json", "-")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["verdict"] == "PASS" and "PASS" in result.stderr
    piped = subprocess.run([sys.executable, "-m", "json.tool"], input=result.stdout, capture_output=True, text=True)
    assert piped.returncode == 0
    junit = _evagate("assess", GRIDWORLD / "risky.ckpt", *gate, "--junit", "-")
    assert junit.returncode == 1 and junit.stdout.lstrip().startswith("<?xml") and "<testsuite" in junit.stdout
    both = _evagate("assess", GRIDWORLD / "safe-eval.ckpt", *gate, "--json", "-", "--junit", "-")
    assert both.returncode == 2 and "--json / --junit" in both.stderr and both.stdout == ""
    assert not (ROOT / "-").exists()


def test_markdown_dash_goes_to_stdout_and_a_history_dash_is_refused(cli, tmp_path, monkeypatch):
    """`--markdown -` prints the summary (the table goes to stderr) and writes no file named '-';
    a ledger is appended to, so `--history -` is bad input; two views on stdout name both options."""
    monkeypatch.chdir(tmp_path)
    gate = ["--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR]
    shown = cli("assess", GRIDWORLD / "risky.ckpt", *gate, "--markdown", "-")
    assert shown.exit_code == 1, shown.output
    assert shown.stdout.startswith("### ") and "FAIL (exit 1)" in shown.stdout.splitlines()[0]
    assert "┏" not in shown.stdout and "FAIL (exit 1)" in shown.stderr
    ledger = cli("assess", GRIDWORLD / "risky.ckpt", *gate, "--history", "-")
    assert ledger.exit_code == 2 and "--history: a ledger is a file" in ledger.stderr
    both = cli("assess", GRIDWORLD / "risky.ckpt", *gate, "--markdown", "-", "--json", "-")
    assert both.exit_code == 2 and "--json / --markdown: only one report can go to stdout" in both.stderr
    assert not (tmp_path / "-").exists()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["assess", "missing.ckpt", "--suite", "suites/gridworld.yaml"], "missing.ckpt: no such checkpoint"),
        (["assess", "policies/gridworld/risky.ckpt", "--suite", "nowhere.yaml"], "nowhere.yaml: no such suite file"),
        (
            ["verify", "policies/gridworld/risky.ckpt", "--suite", "suites/gridworld.yaml", "--predictor", "p.ckpt"],
            "p.ckpt",
        ),
        (
            ["ope", "policies/gridworld/risky.ckpt", "--suite", "suites/gridworld.yaml", "--data", "x.npz"],
            "x.npz: --data",
        ),
    ],
)
def test_a_missing_input_is_reported_before_jax_starts(args, named):
    """A subprocess in which JAX cannot be imported still reports the missing path: one line, exit 2."""
    result = _without_jax(*args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and named in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["assess"], "Missing argument"),
        (["assess", "x.ckpt", "--bogus"], "No such option: --bogus"),
        (["assess", "x.ckpt", "--suite", "s.yaml", "--seed", "abc"], "'--seed'"),
        (["no-such-command"], "No such command"),
    ],
)
def test_a_usage_error_is_one_line_naming_what_is_wrong(args, words):
    """Click's usage errors, in a real process: one line on stderr, exit 2, and where to look."""
    result = _without_jax(*args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("evagate: error: "), result.stderr
    assert words in result.stderr and "--help" in result.stderr and result.stdout == ""


def test_quiet_prints_only_what_was_asked_for_and_verbose_says_more(cli):
    gate = ["--suite", GRIDWORLD_SUITE, "--predictor", PREDICTOR]
    quiet = cli("-q", "assess", GRIDWORLD / "risky.ckpt", *gate)
    assert quiet.exit_code == 1 and quiet.stdout == "" and quiet.stderr == ""  # the exit code says FAIL
    piped = cli("--quiet", "assess", GRIDWORLD / "risky.ckpt", *gate, "--json", "-")
    assert json.loads(piped.stdout)["verdict"] == "FAIL" and piped.stderr == ""
    assert cli("-q", "suite", "validate", "missing.yaml").stderr.startswith("evagate: error:")  # errors stay
    loud = cli("-v", "suite", "validate", GRIDWORLD_SUITE)
    assert loud.exit_code == 0 and "valid suite" in loud.stdout
    assert "evagate: compilation cache" in loud.stderr and "done in" in loud.stderr
    normal = cli("assess", GRIDWORLD / "risky.ckpt", *gate)
    assert "FAIL (exit 1)" in normal.stdout and "done in" not in normal.stderr


def test_help_shows_bracketed_words(cli):
    """Rich reads `[name]` as markup: the help text escapes it, so the words are shown."""

    def words(result):  # the panels' borders and line breaks out of the way
        return " ".join(re.sub("[│╭╮╰╯─]", " ", result.stdout).split())

    onnx, weights = cli("import", "onnx", "--help"), cli("import", "safetensors", "--help")
    assert "pip install 'evagate[onnx]'" in words(onnx)
    assert "torch (NAME.weight [out, in]) or flax (NAME/kernel [in, out])" in words(weights)


@pytest.mark.parametrize(
    "address",
    ["nohostport", "localhost:99999", "host:0", ":1234", "host:12a", "two words:1234", "[]:1234", "h:²", "h:١٢٣٤"]
    + ["fe80::1", "[::1", "host:x:1"],
)
def test_a_coordinator_that_is_not_an_address_is_bad_input(address):
    from evagate.errors import InputError
    from evagate.train.sharding import check_address

    with pytest.raises(InputError, match="is not ADDR:PORT"):
        check_address(address)


@pytest.mark.parametrize(
    "address", ["localhost:1234", "10.0.0.1:65535", "[::1]:8476", "node-3.cluster:1", "[fe80::1%eth0]:99"]
)
def test_a_coordinator_address_is_taken_as_given(address):
    from evagate.train.sharding import check_address

    check_address(address)


def test_more_devices_than_the_run_has_are_refused_before_any_environment_is_built(cli, tmp_path, monkeypatch):
    from evagate.evaluation import measure

    def never(*args, **kwargs):
        raise AssertionError("the suite's environments were built")

    monkeypatch.setattr(measure.SuiteContext, "build", never)
    out = tmp_path / "run"
    result = cli("train", "--suite", GRIDWORLD_SUITE, "--out", out, "--steps", "6400", "--devices", "64")
    assert result.exit_code == 2 and "--devices: asks for 64 devices, but this run has" in result.stderr, result.output


def test_calibrate_refuses_what_it_cannot_do_before_any_rollout(cli, tmp_path, monkeypatch):
    from evagate.gate import calibrate

    def never(*args, **kwargs):
        raise AssertionError("rolled out")

    monkeypatch.setattr(calibrate, "calibration_record", never)
    common = ("calibrate", PREDICTOR, "--suite", GRIDWORLD_SUITE, "--policies", GRIDWORLD / "safe-eval.ckpt")
    kept = cli(*common, "--out", tmp_path / "p.ckpt", "--append", "--transfer-from", GRIDWORLD_SUITE)
    assert kept.exit_code == 2 and "--append: cannot keep calibration" in kept.stderr, kept.output
    # A folder given as the fitted suite is named as what it is, not as the output's problem.
    folder = cli(*common, "--out", tmp_path / "p.ckpt", "--transfer-from", tmp_path)
    assert folder.exit_code == 2 and f"{tmp_path}: is not a regular file" in folder.stderr, folder.output
