"""The shipped examples (the suites and the trained policies and gates of `suites/` and
`policies/`), wherever evagate is installed: inside the wheel (`evagate/_examples/`, put there at
build time by `setup.py`), or beside the package in a source checkout."""

from __future__ import annotations

import shutil
from pathlib import Path

from evagate.errors import InputError

PARTS = ("suites", "policies")


def examples_root() -> Path:
    """The folder that holds `suites/` and `policies/`."""
    package = Path(__file__).resolve().parents[1]
    for root in (package / "_examples", package.parent):
        if all((root / part).is_dir() for part in PARTS):
            return root
    raise InputError("this installation has no examples (suites/ and policies/ are missing)", file=str(package))


def write_examples(destination: Path) -> list[Path]:
    """Copy `suites/` and `policies/` into `destination` (created if missing). Nothing there is
    replaced: an existing `suites` or `policies` in it is bad input. Each part is copied to a
    temporary sibling and renamed into place, so it is whole or absent."""
    root = examples_root()
    if destination.exists() and not destination.is_dir():
        raise InputError("is not a folder", file=str(destination))
    above = destination.absolute().parent
    while not above.exists():
        above = above.parent
    if not above.is_dir():  # a path under a file: no folder can be made there
        raise InputError(f"lies under {above}, a file, not a folder", file=str(destination))
    taken = [part for part in PARTS if (destination / part).exists()]
    if taken:
        raise InputError(f"already has {' and '.join(taken)}; give an empty or new folder", file=str(destination))
    destination.mkdir(parents=True, exist_ok=True)
    written = []
    for part in PARTS:
        staging = destination / f".{part}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(root / part, staging, ignore=shutil.ignore_patterns("__pycache__", ".*"))
        staging.rename(destination / part)
        written.append(destination / part)
    return written
