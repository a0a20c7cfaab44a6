"""The Python API, batch gating and ranking, the versioned records and their JSON Schema, the
ledger, and the error record a stopped command leaves (on the gridworld of appendix G.1, whose
values are known by hand: J_hat = w . returns with w = (1/3, 1/3, 1/3))."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import pytest

import evagate
from evagate.errors import CheckpointError, InputError, RuntimeFailure

ROOT = Path(__file__).resolve().parents[1]
GRID = ROOT / "policies" / "gridworld"
SUITE = ROOT / "suites" / "gridworld.yaml"
SAFE, RISKY, TRAIN1 = GRID / "safe-eval.ckpt", GRID / "risky.ckpt", GRID / "safe-train-1.ckpt"


def test_the_python_api_gates_and_verifies_like_the_commands():
    report = evagate.assess(SAFE, SUITE)  # judged by the suite's pinned predictor
    assert report.passed and report.verdict == "PASS" and report.exit_code == 0
    assert report.estimate.j_hat == pytest.approx(1.0, abs=1e-6)  # returns (1, 1, 1)
    risky = evagate.assess(str(RISKY), SUITE)
    assert not risky.passed and risky.estimate.j_hat == pytest.approx(-8 / 3, abs=1e-5)  # returns (-10, 1, 1)
    record = json.loads(risky.to_json())
    assert record["schema_version"] == 1 and record["kind"] == "assess" and record["verdict"] == "FAIL"
    truth = evagate.verify(RISKY, SUITE, episodes=4)
    assert truth.j_mc == pytest.approx(-10.0) and truth.kind == "verify"  # the risky path's -10, deterministic


def test_evagate_train_stays_the_api_function_after_its_package_is_imported(monkeypatch):
    """Importing `evagate.train.driver` makes Python bind the package to `evagate.train`; every
    later `evagate.train(...)` still reaches `evagate.api.train` with its arguments."""
    import evagate.api
    import evagate.train.driver  # noqa: F401

    calls = []
    monkeypatch.setattr(evagate.api, "train", lambda *args, **kwargs: calls.append((args, kwargs)) or ["bundle"])
    assert evagate.train("suite.yaml", "out", steps=1) == ["bundle"]
    assert evagate.train("suite.yaml", "out", steps=2, beta=0.0) == ["bundle"]
    assert calls == [(("suite.yaml", "out"), {"steps": 1}), (("suite.yaml", "out"), {"steps": 2, "beta": 0.0})]


@pytest.mark.parametrize(
    "settings, field",
    [
        ({"policies": [TRAIN1, SAFE], "kind": "transformer"}, "--kind"),
        ({"policies": [TRAIN1, SAFE], "kind": "neighbours"}, "--kind"),
        ({"zoo": "any.zoo", "intercept": False}, "--intercept"),
    ],
)
def test_a_fit_setting_that_does_not_apply_is_refused_not_ignored(settings, field):
    """From policies the fit is Eq. 51's linear one; a zoo's linear fit always has an intercept."""
    with pytest.raises(InputError) as info:
        evagate.fit(SUITE, **settings)
    assert info.value.field == field


def test_a_fit_from_policies_is_linear_with_the_intercept_asked_for():
    without = evagate.fit(SUITE, policies=[TRAIN1, SAFE])
    with_b = evagate.fit(SUITE, policies=[TRAIN1, SAFE], kind="linear", intercept=True)
    assert without.metadata.predictor.kind == with_b.metadata.predictor.kind == "linear"
    assert float(without.params["b"]) == 0.0 and float(with_b.params["b"]) != 0.0


def test_the_python_api_keeps_the_trust_model(tmp_path):
    unpinned = tmp_path / "unpinned.yaml"
    text = SUITE.read_text()
    unpinned.write_text(text[: text.index("  predictor:")])  # the gate section without its pin
    with pytest.raises(InputError, match="no trusted predictor"):
        evagate.assess(SAFE, unpinned)
    from evagate.bundle import load_bundle

    with pytest.raises(CheckpointError, match="is not the pinned"):  # a loaded bundle is still held to the pin
        evagate.assess(SAFE, SUITE, predictor=load_bundle(TRAIN1))
    with pytest.raises(InputError, match="also the predictor"):  # a candidate never judges itself unpinned
        evagate.assess(SAFE, unpinned, predictor=SAFE)


def test_batch_gating_ranks_by_the_lower_end_and_exits_by_its_rule(cli, tmp_path):
    ranked = cli(
        "assess", RISKY, SAFE, TRAIN1, "--suite", SUITE, "--rank", "--json", "-", "--report-dir", tmp_path / "r"
    )
    assert ranked.exit_code == 0, ranked.output  # a candidate passes: it ships
    batch = json.loads(ranked.stdout)
    assert batch["kind"] == "assess-batch" and batch["ranked"] is True
    order = [Path(row["checkpoint"]["path"]).name for row in batch["candidates"]]
    assert order[-1] == "risky.ckpt" and [row["verdict"] for row in batch["candidates"]] == ["PASS", "PASS", "FAIL"]
    assert [Path(r["checkpoint"]["path"]).name for r in batch["reports"]] == order
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == [
        "risky.json",
        "safe-eval.json",
        "safe-train-1.json",
        "summary.md",
    ]
    assert json.loads((tmp_path / "r" / "risky.json").read_text())["verdict"] == "FAIL"
    assert "ships" in ranked.stderr  # the human view went to stderr, the JSON to stdout
    every = cli("assess", SAFE, RISKY, "--suite", SUITE)
    assert every.exit_code == 1 and "not every candidate passes" in every.stdout  # unranked: all must pass
    assert "risky: fail threshold: J_hat = " in every.stdout and "safe-eval: fail" not in every.stdout, every.stdout
    none = cli("assess", RISKY, RISKY, "--suite", SUITE, "--rank")
    assert none.exit_code == 1 and "no candidate passes" in none.stdout


def test_the_batch_api_ranks_with_the_same_draws():
    batch = evagate.assess_many([RISKY, TRAIN1, SAFE], SUITE, rank=True)
    assert batch.passed and batch.best is not None and batch.best.passed
    lowers = [row.lower for row in batch.candidates if row.verdict == "PASS"]
    assert lowers == sorted(lowers, reverse=True)
    assert {r.provenance.seed for r in batch.reports} == {0}


def test_the_schema_accepts_every_record_and_refuses_what_is_not_one(cli, tmp_path, record_validator):
    printed = cli("report", "schema")
    assert printed.exit_code == 0
    schema = json.loads(printed.stdout)
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    out = tmp_path / "risky.json"
    assert cli("assess", RISKY, "--suite", SUITE, "--json", out).exit_code == 1
    record = json.loads(out.read_text())
    # The shipped G.1 calibration cannot bound zeta: +inf and -inf are kept apart, not null.
    assert record["estimate"]["zeta"] == "Infinity" and record["estimate"]["lower"] == "-Infinity"
    validator.validate(record)
    assert math.isinf(float(record["estimate"]["zeta"]))
    for broken in (
        {**record, "verdict": "MAYBE"},
        {**record, "schema_version": 2},
        {**record, "estimate": {**record["estimate"], "zeta": None}},
        {k: v for k, v in record.items() if k != "checkpoint"},
    ):
        assert list(validator.iter_errors(broken)), broken.get("verdict")
    one = json.loads(cli("report", "schema", "--kind", "error").stdout)
    assert (
        one["$ref"] == "#/$defs/ErrorRecord" and one["$defs"]["ErrorRecord"]["properties"]["kind"]["const"] == "error"
    )
    assert cli("report", "schema", "--kind", "nonsense").exit_code == 2


def test_the_ledger_keeps_every_run_and_draws_its_history(cli, tmp_path):
    ledger = tmp_path / "gate.jsonl"
    assert cli("assess", SAFE, "--suite", SUITE, "--history", ledger).exit_code == 0
    assert cli("assess", RISKY, SAFE, "--suite", SUITE, "--rank", "--history", ledger).exit_code == 0
    lines = ledger.read_text().splitlines()
    assert [json.loads(line)["kind"] for line in lines] == ["assess", "assess-batch"]
    shown = cli("report", "history", ledger, "--plot", tmp_path / "history.png")
    assert shown.exit_code == 0, shown.output
    assert "2 gate runs, 3 candidates gated" in shown.stdout and shown.stdout.count("FAIL") == 1
    assert (tmp_path / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    damaged = tmp_path / "damaged-ledger.txt"  # not .jsonl: the schema check of written records would flag it
    damaged.write_text(ledger.read_text() + '{"schema_version": 1, "kind": "assess", "verdict": "PASS"}\n')
    broken = cli("report", "history", damaged)
    assert broken.exit_code == 2 and "line 3" in broken.stderr


def test_a_command_that_stops_still_leaves_a_record(cli, tmp_path, monkeypatch):
    import evagate.gate.assess

    def fails(*args, **kwargs):
        raise RuntimeFailure("the environment returned NaN rewards")

    monkeypatch.setattr(evagate.gate.assess, "assess", fails)
    out, xml = tmp_path / "gate.json", tmp_path / "gate.xml"
    stopped = cli("assess", SAFE, "--suite", SUITE, "--json", out, "--junit", xml)
    assert stopped.exit_code == 3 and "NaN rewards" in stopped.stderr
    record = json.loads(out.read_text())
    assert record["kind"] == "error" and record["exit_code"] == 3 and "NaN rewards" in record["errors"][0]
    assert '<error message="the environment returned NaN rewards" type="exit 3"' in xml.read_text()
    # A refused output path never receives an error record: it is not armed yet.
    before = SUITE.read_bytes()
    refused = cli("assess", SAFE, "--suite", SUITE, "--json", SUITE)
    assert (
        refused.exit_code == 2
        and "an output never replaces an input" in refused.stderr
        and SUITE.read_bytes() == before
    )


@pytest.mark.parametrize("page", ["README.md", "docs/python-api.md"])
def test_the_documented_python_examples_run(page, monkeypatch, capsys):
    """Every ```python block of the page runs as written, from the repository root."""
    text = (ROOT / page).read_text()
    blocks = [block.split("```", 1)[0] for block in text.split("```python\n")[1:]]
    assert blocks
    monkeypatch.chdir(ROOT)
    for block in blocks:
        exec(compile(block, page, "exec"), {"__name__": "__example__"})
    if page == "docs/python-api.md":
        printed = capsys.readouterr().out
        assert "risky: J = -10.0 by Monte Carlo, J_hat = -2.667" in printed


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda out: evagate.train(SUITE, out, steps="1000"), "steps"),
        (lambda out: evagate.train(SUITE, out, steps=0), "steps"),
        (lambda out: evagate.train(SUITE, out, steps=1000, seeds=0), "seeds"),
        (lambda out: evagate.train(SUITE, out, steps=1000, seed=2**32), "seed"),
        (lambda out: evagate.train(SUITE, out, steps=1000, checkpoint_every=0), "checkpoint_every"),
        (lambda out: evagate.train(SUITE, out, steps=1000, beta="0,0.1"), "--beta"),
        (lambda out: evagate.train(SUITE, out, steps=1000, beta=math.inf), "--beta"),
        (lambda out: evagate.train(SUITE, out, steps=1000, num_envs=0), "num_envs"),
        (lambda out: evagate.train(SUITE, out, steps=1000, lr=math.inf), "lr"),
        (lambda out: evagate.train(SUITE, out, steps=1000, lr=1e300), "lr"),  # inf in float32
        (lambda out: evagate.train(SUITE, out, steps=1000, lr=-1.0), "lr"),
        (lambda out: evagate.train(SUITE, out, steps=1000, assessment_pairing="x"), "assessment_pairing"),
        (lambda out: evagate.train(SUITE, out, steps=1000, learning_rate=0.1), "learning_rate"),
        (lambda out: evagate.train(SUITE, out, steps=1000, devices=0), "--devices"),
        (lambda out: evagate.verify(RISKY, SUITE, episodes=10**12), "episodes"),
        (lambda out: evagate.verify(RISKY, SUITE, episodes=-1), "episodes"),
        (lambda out: evagate.verify(RISKY, SUITE, seed=1.5), "seed"),
        (lambda out: evagate.assess(RISKY, SUITE, threshold="1"), "threshold"),
        (lambda out: evagate.assess_many(str(RISKY), SUITE), "candidates"),
        (lambda out: evagate.fit(SUITE, policies=str(TRAIN1)), "policies"),
        (
            lambda out: evagate.calibrate(GRID / "predictor.ckpt", SUITE, policies=[SAFE], episodes=0, out=out),
            "episodes",
        ),
    ],
)
def test_the_python_api_refuses_bad_arguments_with_a_typed_error(tmp_path, call, field):
    """As the commands refuse them: an InputError naming the argument, before any work, and no
    folder left behind."""
    with pytest.raises(InputError) as refused:
        call(tmp_path / "out")
    assert refused.value.field == field, refused.value.one_line()
    assert not (tmp_path / "out").exists()


def test_the_python_api_never_trains_into_a_folder_of_other_files(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="holds files that are not a training run's"):
        evagate.train(SUITE, tmp_path / "mine", steps=1000)
    (tmp_path / "file").write_text("mine")
    with pytest.raises(InputError, match="is a file"):
        evagate.train(SUITE, tmp_path / "file", steps=1000)
    assert (tmp_path / "mine" / "notes.txt").read_text() == (tmp_path / "file").read_text() == "mine"


def test_calibrate_takes_the_predictor_as_a_loaded_bundle(tmp_path):
    from evagate.bundle import load_bundle

    predictor = load_bundle(GRID / "predictor.ckpt")
    done = evagate.calibrate(predictor, SUITE, policies=[SAFE, RISKY], episodes=4, out=tmp_path / "p.ckpt")
    assert done.path == tmp_path / "p.ckpt" and done.record.policies == 2


def test_a_policy_that_became_nan_in_training_is_a_failed_run_not_a_bundle(tmp_path):
    """Its loss can stay finite on the update that broke it (the loss is the parameters' before it)."""
    from types import SimpleNamespace

    import numpy as np

    from evagate.train.driver import check_finite_policies

    finite = SimpleNamespace(policy_params={"w": np.ones((2, 3)), "b": np.zeros(3)})
    check_finite_policies(finite, 4, tmp_path)
    broken = SimpleNamespace(policy_params={"w": np.ones((2, 3)), "b": np.array([0.0, np.nan, 0.0])})
    with pytest.raises(RuntimeFailure, match="NaN or infinite by update 4"):
        check_finite_policies(broken, 4, tmp_path)
