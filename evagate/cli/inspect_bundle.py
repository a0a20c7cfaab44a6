"""`evagate inspect`: what a bundle holds, read from its metadata (without JAX)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from evagate.cli.common import Checkpoint, app, new_console, run_command
from evagate.cli.paths import require_existing
from evagate.errors import InputError


@app.command()
def inspect(
    checkpoint: Checkpoint,
    sha256: Annotated[
        bool, typer.Option("--sha256", help="print only the content sha256 (what a pin names), every array checked")
    ] = False,
    json_all: Annotated[bool, typer.Option("--json", help="print the whole metadata record as JSON")] = False,
) -> None:
    """What a bundle holds: environments, networks, training, calibration, hashes (a summary, without JAX)."""

    def body() -> int:
        require_existing({"CHECKPOINT": checkpoint})
        if sha256 and json_all:
            raise InputError("prints only the hash; give --sha256 or --json, not both", field="--sha256")
        if sha256:  # a pin names what was verified: every array is read and checked
            from evagate.bundle import load_bundle

            typer.echo(load_bundle(checkpoint).sha256)
            return 0
        from evagate.bundle_metadata import read_metadata

        metadata = read_metadata(checkpoint)
        if json_all:
            typer.echo(json.dumps(metadata.model_dump(mode="json"), indent=2))
            return 0
        render_inspect(checkpoint, metadata, new_console())
        return 0

    run_command(body)


def render_inspect(path: Path, metadata, console) -> None:
    """The bundle's summary: one line per part."""
    from rich.markup import escape
    from rich.table import Table

    from evagate.gate.calibration_record import Calibration

    table = Table(show_header=False, title=escape(f"{path}: a {metadata.bundle_kind} bundle"))
    table.add_column("field", style="bold")
    table.add_column("value")
    envs = metadata.env
    table.add_row("environments", escape(f"deployment {envs.get('deployment')}, assessment {envs.get('assessment')}"))
    space = metadata.action_space
    actions = f"{space.get('n')} discrete" if space.get("kind") == "discrete" else f"box {space.get('shape')}"
    table.add_row("observation, actions", escape(f"{metadata.observation_shape}; {actions}"))
    parameters = sum(int(np.prod(record.shape)) for record in metadata.arrays.values())
    for part, spec in (("policy", metadata.policy), ("predictor", metadata.predictor)):
        if spec is not None:
            count = sum(int(np.prod(r.shape)) for name, r in metadata.arrays.items() if name.startswith(f"{part}/"))
            config = ", ".join(f"{key} {value}" for key, value in spec.config.items() if key != "observation_shape")
            table.add_row(part, escape(f"{spec.kind} ({count:,} parameters): {config}"))
    if metadata.suite is not None:
        table.add_row(
            "tied to suite",
            escape(
                f"{metadata.suite.name} (protocol {metadata.suite.protocol_sha256[:12]}, file {metadata.suite.sha256[:12]})"
            ),
        )
    training = metadata.training or {}
    if training:
        config = training.get("config", {})
        steps = config.get("total_timesteps")
        batch = [config.get("num_envs"), config.get("num_steps")]
        if all(isinstance(n, int) and n > 0 for n in [steps, *batch]):
            # training runs whole updates (at least one): what it trained, beside what was asked
            trained = max(1, steps // (batch[0] * batch[1])) * batch[0] * batch[1]
            steps = f"{trained:,}" + (f" (asked {config['total_timesteps']:,})" if trained != steps else "")
        made = [
            f"{key} {value}"
            for key, value in (
                ("beta", config.get("beta")),
                ("steps", steps),
                ("seed", training.get("seed")),
                ("method", training.get("method")),
                ("zoo", training.get("zoo")),
                ("fit policies", training.get("fit_policies")),
            )
            if value is not None
        ]
        imported = training.get("imported")
        if isinstance(imported, dict) and imported:  # `evagate import` / `from_params`: where the weights came from
            made.append(
                "imported "
                + " ".join(
                    f"{key} {str(imported[key])[:12] if key == 'sha256' else imported[key]}"
                    for key in ("from", "file", "sha256", "output", "converted")
                    if key in imported
                )
            )
        table.add_row("made by", escape(", ".join(made) or "(no details recorded)"))
    if metadata.calibration is not None:
        record = Calibration.from_metadata(metadata.calibration, str(path))
        table.add_row(
            "calibration",
            escape(f"{record.policies} {record.provenance} policies: {metadata.calibration.get('note', '')}"),
        )
    else:
        table.add_row("calibration", "none (this bundle cannot judge a candidate)")
    table.add_row("arrays", f"{len(metadata.arrays)} ({parameters:,} values)")
    table.add_row("written with", escape(", ".join(f"{k} {v}" for k, v in metadata.versions.items())))
    console.print(table)
    # Whole, never cut to the width: a pin copies it. Only the metadata is checked here.
    console.print(f"content sha256 {metadata.content_sha256}", highlight=False, soft_wrap=True)
    console.print("(the metadata is checked; --sha256 and every command that loads the bundle check its arrays too)")
