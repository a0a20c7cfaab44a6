"""Reading files that may come from an attacker, within stated limits.

- `regular_file` refuses symlinks, FIFOs, devices and files over a size limit before anything is
  read, so a link to `/dev/zero` or a named pipe cannot grow memory or hang a command.
- `check_tree` does the same for every entry of a folder (a bundle).
- `load_npz` reads an `.npz` archive without trusting what it claims: it counts the arrays, and
  checks each array's declared shape and dtype against a byte limit from its `.npy` header before
  numpy allocates it (numpy allocates what the header says, and a zip entry inflates to whatever
  its compressed stream holds).

Every refusal is an `InputError` naming the file and the field: exit 2.
"""

from __future__ import annotations

import os
import stat
import zipfile
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from evagate.errors import InputError

MIB = 1024 * 1024
NPZ_MAX_ARRAYS = 256
NPZ_MAX_BYTES = 1024 * MIB  # all arrays of one archive, decompressed
BUNDLE_MAX_BYTES = 4096 * MIB
BUNDLE_MAX_ENTRIES = 10_000
NPY_HEADERS = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}


def as_float32(values: np.ndarray) -> np.ndarray:
    """`values` narrowed to float32 as a kernel will read them: a float64 beyond float32's range
    becomes infinite and a tiny one 0, silently, so that the caller's finiteness check sees them."""
    with np.errstate(over="ignore", under="ignore"):
        return np.asarray(values).astype(np.float32)


def regular_file(path: Path, max_bytes: int, field: str | None = None, what: str = "file") -> Path:
    """`path` itself (not a link's target) is a regular file of at most `max_bytes`."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        raise InputError(f"no such {what}", file=str(path), field=field) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", file=str(path), field=field) from None
    if stat.S_ISLNK(info.st_mode):
        raise InputError(f"is a symbolic link; a {what} must be a regular file", file=str(path), field=field)
    if not stat.S_ISREG(info.st_mode):
        raise InputError(
            f"is not a regular file (a pipe, device or folder); a {what} must be one", file=str(path), field=field
        )
    if info.st_size > max_bytes:
        raise InputError(
            f"is {info.st_size:,} bytes, over the limit of {max_bytes:,} for a {what}", file=str(path), field=field
        )
    return path


def check_tree(
    root: Path, max_bytes: int = BUNDLE_MAX_BYTES, max_entries: int = BUNDLE_MAX_ENTRIES, what: str = "bundle"
) -> None:
    """Every entry under `root` is a folder or a regular file (no links, pipes or devices); together
    at most `max_entries` entries and `max_bytes` bytes."""
    try:
        top = os.lstat(root)
    except FileNotFoundError:
        raise InputError(f"no such {what}", file=str(root)) from None
    if stat.S_ISLNK(top.st_mode):
        raise InputError(f"is a symbolic link; a {what} must be a folder", file=str(root))
    entries, total = 0, 0
    for folder, dirs, files in os.walk(root, followlinks=False):
        for name in (*dirs, *files):
            entries += 1
            if entries > max_entries:
                raise InputError(f"holds more than {max_entries:,} entries", file=str(root))
            path = os.path.join(folder, name)
            info = os.lstat(path)
            if stat.S_ISLNK(info.st_mode):
                raise InputError(
                    f"holds a symbolic link ({os.path.relpath(path, root)}); a {what} holds only "
                    "folders and regular files",
                    file=str(root),
                )
            if not (stat.S_ISDIR(info.st_mode) or stat.S_ISREG(info.st_mode)):
                raise InputError(f"holds a pipe, socket or device ({os.path.relpath(path, root)})", file=str(root))
            total += info.st_size if stat.S_ISREG(info.st_mode) else 0
            if total > max_bytes:
                raise InputError(f"is larger than the limit of {max_bytes:,} bytes for a {what}", file=str(root))


def load_npz(
    path: Path, field: str | None = None, max_bytes: int = NPZ_MAX_BYTES, max_arrays: int = NPZ_MAX_ARRAYS
) -> dict[str, np.ndarray]:
    """The arrays of an `.npz` file, each checked before it is read: at most `max_arrays`, no
    object arrays, and their declared sizes together at most `max_bytes`."""
    regular_file(path, max_bytes, field, what=".npz file")
    where = dict(file=str(path), field=field)
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise InputError(f"not a readable .npz file ({type(exc).__name__})", **where) from None
    arrays: dict[str, np.ndarray] = {}
    with archive:
        members = archive.infolist()
        if len(members) > max_arrays:
            raise InputError(f"holds {len(members)} arrays (at most {max_arrays})", **where)
        declared = 0
        for member in members:
            name = member.filename.removesuffix(".npy")
            if name in arrays:  # numpy keeps the last copy, another reader the first
                raise InputError(f"holds array '{name}' twice", **where)
            try:
                with archive.open(member) as stream:
                    version = npy_format.read_magic(stream)
                    if version not in NPY_HEADERS:
                        raise InputError(f"array '{name}' has .npy format {version}, which is not read", **where)
                    shape, fortran, dtype = NPY_HEADERS[version](stream)
                    if dtype.hasobject:
                        raise InputError(f"array '{name}' holds Python objects (only numeric arrays are read)", **where)
                    size = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    declared += size
                    if declared > max_bytes:
                        raise InputError(f"its arrays declare more than the limit of {max_bytes:,} bytes", **where)
                    if size > member.file_size:
                        raise InputError(
                            f"array '{name}' declares {size:,} bytes but its entry holds {member.file_size:,}", **where
                        )
                    data = np.frombuffer(stream.read(size), dtype=dtype)
            except InputError:
                raise
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
                raise InputError(f"array '{name}' is not readable ({type(exc).__name__})", **where) from None
            if data.size * dtype.itemsize != size:
                raise InputError(f"array '{name}' is truncated", **where)
            arrays[name] = data.reshape(shape, order="F" if fortran else "C").copy()
    return arrays
