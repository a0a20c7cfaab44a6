"""The `evagate` command line. It only parses, prints and exits: the work happens in the library,
and `common.run_command` is the one place where typed errors become exit codes (docs/contracts.md,
'Exit codes').

Heavy modules (JAX, orbax) are imported inside the commands that need them, so `suite validate`
and `suite schema` answer without starting JAX. Importing a command module registers its commands
on `app`; the order below is the order of `evagate --help`.
"""

from evagate.cli import examples, gate, imports, inspect_bundle, ope, report, suite, train, zoo  # noqa: F401  (registers the commands)
from evagate.cli.common import app, main

__all__ = ["app", "main"]
