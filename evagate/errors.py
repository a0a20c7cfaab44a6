"""Typed errors. Each carries its exit code; only the CLI (`evagate.cli.common.run_command`) turns them into an exit.

Exit codes (docs/contracts.md): 0 PASS / done, 1 FAIL, 2 bad input, 3 runtime error.
"""

from __future__ import annotations

EXIT_PASS = 0
EXIT_FAIL = 1
EXIT_BAD_INPUT = 2
EXIT_RUNTIME = 3


class EvagateError(Exception):
    """Base class: a one-line message naming the file and the field it concerns."""

    exit_code = EXIT_RUNTIME

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.file = file
        self.field = field

    def one_line(self) -> str:
        where = ": ".join(str(part) for part in (self.file, self.field) if part)
        text = f"{where}: {self.message}" if where else self.message
        return " ".join(text.split())  # never more than one line


class InputError(EvagateError):
    """Something the user gave is wrong: missing file, malformed suite, wrong checkpoint."""

    exit_code = EXIT_BAD_INPUT


class SuiteError(InputError):
    """The suite file is missing, malformed, or inconsistent."""

    problems: list[tuple[str, str]]  # (field, message) of every invalid field, where validation set it


class CheckpointError(InputError):
    """A bundle is missing, corrupt, truncated, or does not fit the suite."""


class EnvironmentSpecError(InputError):
    """An environment id is unknown or a stored state does not fit the environment."""


class RuntimeFailure(EvagateError):
    """Something went wrong while running: NaN returns, an environment that fails."""

    exit_code = EXIT_RUNTIME
