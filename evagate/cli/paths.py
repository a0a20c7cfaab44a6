"""The paths a command reads and writes, checked before any work: inputs exist and can be looked
up, outputs are UTF-8 names the file system takes, in folders that accept files, never one of the
command's inputs, and never one another's."""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Optional

from evagate.errors import InputError

MAX_PATH_BYTES = 4096  # a whole path's length on Linux (PATH_MAX), its final NUL included

STDOUT_PATH = "-"  # an output path meaning standard output
PNG_OUTPUTS = frozenset({"--plot"})  # outputs written as PNG images
STDOUT_VIEWS = frozenset({"--json", "--junit", "--markdown"})  # the outputs '-' may send to stdout
MISSING = {"CHECKPOINT": "no such checkpoint", "--suite": "no such suite file"}


def to_stdout(path: Optional[Path]) -> bool:
    return path is not None and str(path) == STDOUT_PATH


def shown_path(path: Path | str) -> str:
    """A path as text that can be printed and written to a report: bytes that are not UTF-8 (which
    Python carries as surrogates) are shown as escapes."""
    return str(path).encode("utf-8", "backslashreplace").decode("utf-8")


def check_path_text(path: Path, option: str) -> None:
    """A path the command reads or writes is UTF-8 text (reports record it, as JSON), and it and
    each of its names fit the file system (4095 and 255 bytes): refused as bad input before any work."""
    from evagate.runtime.atomic import MAX_NAME_BYTES

    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError("is not valid UTF-8; rename it", file=shown_path(path), field=option) from None
    total = len(os.fsencode(os.path.abspath(text)))
    if total >= MAX_PATH_BYTES:
        raise InputError(f"is {total} bytes long; a path has fewer than {MAX_PATH_BYTES}", file=text, field=option)
    long = [part for part in Path(text).parts if len(part.encode()) > MAX_NAME_BYTES]
    if long:
        raise InputError(
            f"holds a name of {len(long[0].encode())} bytes; a file name has at most {MAX_NAME_BYTES}",
            file=text,
            field=option,
        )


def path_exists(path: Path, option: str) -> bool:
    """`path.exists()`, with a path the system cannot even look up (too long) as bad input."""
    check_path_text(path, option)
    try:
        os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return False
    except OSError as exc:  # too long, a loop of links, no permission to look
        raise InputError(f"cannot be read ({exc.strerror})", file=str(path), field=option) from None
    return True


def require_existing(paths: dict[str, Optional[Path]]) -> None:
    """Every input path given exists: checked first, before JAX starts, so a typo is reported at
    once. `paths` maps an option (or argument) name to its path; None is not given."""
    for option, path in paths.items():
        if path is not None and not path_exists(Path(path), option):
            if option in MISSING:  # the words the loaders use, for the inputs every command has
                raise InputError(MISSING[option], file=str(path))
            raise InputError("no such file or folder", file=str(path), field=option)


def refuse_replacing_inputs(outputs: Mapping[str, Optional[Path]], inputs: list[Optional[Path]]) -> None:
    """No output is one of the command's inputs, a folder holding one, or a path inside one (a zoo,
    a bundle), `--overwrite` or not: what the command reads is never what it replaces."""
    given = [Path(path).resolve() for path in inputs if path is not None]
    for option, path in outputs.items():
        if path is None or to_stdout(path):
            continue
        target = Path(path).resolve()
        for source in given:
            if target == source or source.is_relative_to(target) or target.is_relative_to(source):
                raise InputError(
                    f"would replace the command's input {source}; an output never replaces an input",
                    file=str(path),
                    field=option,
                )


def check_new_outputs(
    outputs: Mapping[str, Path], inputs: list[Optional[Path]], overwrite: bool, files: bool = False
) -> None:
    """What a command writes (a bundle, a suite and its files): never one of its inputs, and an
    existing one only with `--overwrite`. With `files`, each output is one file, so a folder at its
    path is refused, `--overwrite` or not."""
    from evagate.runtime.atomic import refuse_existing

    for option, path in outputs.items():
        check_path_text(path, option)
    refuse_replacing_inputs(outputs, inputs)
    for option, path in outputs.items():
        if files and path_exists(path, option) and path.is_dir():
            raise InputError("is a folder; give a file path", file=str(path), field=option)
        refuse_existing(path, overwrite)


def check_output_paths(
    outputs: dict[str, Optional[Path]], inputs: list[Optional[Path]], make_folders: Collection[str] = ()
) -> None:
    """Every output path is checked before any work, so a run never writes one report and then fails
    on the next: not a folder, in a folder that exists and can be written (for the options in
    `make_folders`, one the command will make: the nearest folder that exists can be written), not one of the inputs,
    and not another output's path."""
    dashes = [option for option, path in outputs.items() if to_stdout(path)]
    for option in dashes:
        if option not in STDOUT_VIEWS:
            raise InputError("cannot go to stdout ('-'); give a file path", field=option)
    if len(dashes) > 1:
        raise InputError("only one report can go to stdout ('-')", field=" / ".join(dashes))
    for option, path in outputs.items():
        if path is not None and not to_stdout(path) and path_exists(path, option) and path.is_dir():
            raise InputError("is a folder; give a file path", file=str(path), field=option)
    refuse_replacing_inputs(outputs, inputs)
    named: dict[Path, str] = {}
    for option, path in outputs.items():
        if path is None or to_stdout(path):
            continue
        if path.resolve() in named:
            raise InputError(
                f"is also {named[path.resolve()]}'s path; each view needs its own", file=str(path), field=option
            )
        named[path.resolve()] = option
        if option in PNG_OUTPUTS and path.suffix.lower() != ".png":
            raise InputError("is not a .png file name; the plot is written as PNG", file=str(path), field=option)
        parent = path.absolute().parent
        if option in make_folders:
            while not parent.exists() and parent != parent.parent:
                parent = parent.parent
        if not parent.is_dir():
            problem = "is not a folder" if parent.exists() else "does not exist"
            raise InputError(f"folder {parent} {problem}", file=str(path), field=option)
        if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
            raise InputError("cannot be written here (permissions)", file=str(path), field=option)
        _probe_writable(parent, path, option)


def _probe_writable(folder: Path, path: Path, option: str) -> None:
    """Create and remove a temporary file in `folder`, as the atomic write will: a folder whose
    permissions say yes but which refuses files (a read-only mount, /proc) is found before any
    work, not after the gate has run."""
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".evagate-probe-")
    except OSError as exc:
        raise InputError(f"cannot be written here ({exc.strerror})", file=str(path), field=option) from None
    os.close(fd)
    Path(probe).unlink(missing_ok=True)
