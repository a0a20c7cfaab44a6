"""The examples command: the shipped suites and policies, written where a user can run them."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from evagate.cli.common import app, run_command, say


@app.command()
def examples(
    destination: Annotated[Path, typer.Argument(help="folder to write suites/ and policies/ into")] = Path("."),
) -> None:
    """Write the shipped example suites and policies into DESTINATION (nothing there is replaced)."""

    def body() -> int:
        from evagate.runtime.examples import write_examples

        for path in write_examples(destination):
            say(f"wrote {path}/")
        say(
            "try: evagate assess policies/gridworld/safe-eval.ckpt --suite suites/gridworld.yaml "
            f"--predictor policies/gridworld/predictor.ckpt   (in {destination})"
        )
        return 0

    run_command(body)
