"""Import commands: a policy trained elsewhere becomes a bundle (docs/importing.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from evagate.cli.common import OverwriteOpt, import_app, parse_floats, run_command, say
from evagate.cli.paths import check_new_outputs, require_existing
from evagate.errors import InputError

EnvOpt = Annotated[
    str, typer.Option("--env", help="the environment id the policy acts in (its deployment environment)")
]
OutOpt = Annotated[Path, typer.Option("--out", help="the bundle to write (NAME.ckpt)")]
AssessmentEnvOpt = Annotated[
    Optional[str], typer.Option(help="where the suite assesses it, when not --env (a simulator, say)")
]
DeterministicOpt = Annotated[
    bool, typer.Option("--deterministic", help="act by the mode (argmax, the mean) instead of sampling")
]


def _report(bundle) -> None:
    made = (bundle.metadata.training or {}).get("imported", {})
    say(
        f"wrote {bundle.path}: a {bundle.policy.kind} policy ({made.get('converted', 'native')}), sha256 {bundle.sha256}"
    )


@import_app.command("onnx")
def import_onnx(
    model: Annotated[Path, typer.Argument(help="the ONNX graph: observations [N, *obs] -> one output [N, A]")],
    env: EnvOpt,
    out: OutOpt,
    output: Annotated[
        str, typer.Option(help="what the graph outputs: logits, probs (discrete actions) or mean (continuous)")
    ] = "logits",
    log_std: Annotated[
        Optional[str], typer.Option(help="with --output mean: the Gaussian's log std, one value or one per action")
    ] = None,
    deterministic: DeterministicOpt = False,
    assessment_env: AssessmentEnvOpt = None,
    keep_graph: Annotated[
        bool, typer.Option("--keep-graph", help="run the graph with onnxruntime even where it could become native")
    ] = False,
    overwrite: OverwriteOpt = False,
) -> None:
    """A bundle from an ONNX policy: a dense chain becomes a native kind; any other graph runs on
    the host through onnxruntime (pip install 'evagate\\[onnx]')."""  # \\[: rich reads [onnx] as markup

    def body() -> int:
        require_existing({"MODEL": model})
        check_new_outputs({"--out": out}, [model], overwrite)
        from evagate.importing.onnx_graph import import_onnx as run_import

        if log_std and output != "mean":
            raise InputError(f"sets a Gaussian's spread: it needs --output mean, not {output}", field="--log-std")
        spread = parse_floats(log_std, "--log-std") if log_std else ()
        bundle = run_import(
            model,
            env=env,
            out=out,
            output=output,
            log_std=spread,
            deterministic=deterministic,
            assessment_env=assessment_env,
            keep_graph=keep_graph,
            overwrite=overwrite,
        )
        _report(bundle)
        return 0

    run_command(body)


@import_app.command("safetensors")
def import_safetensors(
    weights: Annotated[Path, typer.Argument(help="the weights (.safetensors)")],
    kind: Annotated[str, typer.Option(help="categorical-mlp (discrete actions) or gaussian-mlp (continuous)")],
    layout: Annotated[str, typer.Option(help="torch (NAME.weight \\[out, in]) or flax (NAME/kernel \\[in, out])")],
    env: EnvOpt,
    out: OutOpt,
    activation: Annotated[str, typer.Option(help="the hidden layers' activation (Stable-Baselines3: tanh)")] = "tanh",
    prefix: Annotated[str, typer.Option(help="only the arrays whose names start with this")] = "",
    deterministic: DeterministicOpt = False,
    assessment_env: AssessmentEnvOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """A bundle from an MLP policy's weights (Stable-Baselines3's MlpPolicy is found by its names)."""

    def body() -> int:
        require_existing({"WEIGHTS": weights})
        check_new_outputs({"--out": out}, [weights], overwrite)
        from evagate.importing.safetensors_weights import import_safetensors as run_import

        bundle = run_import(
            weights,
            kind=kind,
            layout=layout,
            env=env,
            out=out,
            activation=activation,
            prefix=prefix,
            deterministic=deterministic,
            assessment_env=assessment_env,
            overwrite=overwrite,
        )
        _report(bundle)
        return 0

    run_command(body)
