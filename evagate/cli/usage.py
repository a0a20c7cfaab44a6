"""Usage errors as one line, like every other bad input (docs/contracts.md, "Exit codes")."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any, Optional

import typer
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
from typer.core import TyperGroup

from evagate.errors import EXIT_RUNTIME


class OneLineUsageErrors(TyperGroup):
    """A usage error (a missing argument, an unknown option, a value click rejects) is one line on
    stderr, `evagate: error: ...`, exit 2, like every other bad input; typer would draw a box."""

    def main(
        self,
        args: Optional[Sequence[str]] = None,
        prog_name: Optional[str] = None,
        complete_var: Optional[str] = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        try:
            result = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except NoArgsIsHelpError as exc:  # `evagate` or `evagate suite` alone: the help, as asked
            if not standalone_mode:
                raise
            typer.echo(exc.ctx.get_help() if exc.ctx else exc.format_message(), err=True)
            sys.exit(exc.exit_code)
        except ClickException as exc:
            if not standalone_mode:
                raise
            message = " ".join(exc.format_message().split())
            context = getattr(exc, "ctx", None)
            hint = f" (see '{context.command_path} --help')" if isinstance(exc, UsageError) and context else ""
            typer.echo(f"evagate: error: {message}{hint}", err=True)
            sys.exit(exc.exit_code)
        except typer.Abort:  # end of input at a prompt: a runtime failure, as an interrupt is
            if not standalone_mode:
                raise
            typer.echo("evagate: aborted", err=True)
            sys.exit(EXIT_RUNTIME)
        if standalone_mode:
            sys.exit(result if isinstance(result, int) else 0)
        return result
