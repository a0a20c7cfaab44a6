"""Atomic file writes: a temporary sibling, renamed into place, so a reader (or a user whose file
is being replaced) never sees half a file, and an interrupted write leaves the old one intact.
`exchange` swaps two paths in one step where the kernel can; `exclusive_lock` keeps a second
writer out."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import functools
import hashlib
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

from evagate.errors import InputError, RuntimeFailure


def _default_mode() -> int:
    # mkstemp creates files readable by their owner only; a report or a data file should get the
    # permissions any other new file would (0666 less the umask), so CI artifacts stay readable.
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


MAX_NAME_BYTES = 255  # a file name's length on Linux file systems (NAME_MAX)
_SIBLING_STEM_BYTES = 160  # room left in a hidden sibling's name for its tag and random part


def sibling_stem(name: str) -> str:
    """`name`, or for a long one its start and a hash of the whole, so that a hidden sibling
    (`.STEM.tmp-XXXXXXXX`, `.STEM.lock`) fits in a file name where `name` itself fits; the same
    `name` always gives the same stem (a lock file must be found again)."""
    if len(os.fsencode(name)) <= _SIBLING_STEM_BYTES:
        return name
    head = os.fsencode(name)[: _SIBLING_STEM_BYTES - 17].decode(errors="ignore")
    return f"{head}~{hashlib.sha256(os.fsencode(name)).hexdigest()[:16]}"


def hidden_sibling(path: Path, tag: str) -> Path:
    """A hidden file or folder beside `path` named for it: `.NAME.TAG`."""
    return path.with_name(f".{sibling_stem(path.name)}.{tag}")


@contextlib.contextmanager
def named_write_failure(path: str | Path) -> Iterator[None]:
    """An OS error while `path` is written (a full disk, a folder that became read-only or vanished)
    becomes a `RuntimeFailure` naming it (exit 3), not an exception that names no file. A
    `FileExistsError` passes through: writers use it to learn that another one got there first."""
    try:
        yield
    except FileExistsError:
        raise
    except OSError as exc:
        raise RuntimeFailure(f"could not be written: {exc.strerror or exc}", file=str(path)) from None


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    path = Path(path)
    with named_write_failure(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{sibling_stem(path.name)}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
            os.chmod(tmp, _default_mode())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


_RENAME_NOREPLACE = 1  # linux/fs.h
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


@functools.lru_cache(maxsize=1)
def _renameat2():
    """The C library's renameat2, or None where there is none."""
    try:
        function = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return function


def rename_new(source: Path, target: Path) -> None:
    """Rename `source` to `target` only if nothing is at `target`, in one step
    (renameat2(RENAME_NOREPLACE)): of two writers of a new path, the second gets FileExistsError
    instead of replacing the first's. Where the kernel cannot, the check and the rename are two
    steps."""
    renameat2 = _renameat2()
    if renameat2 is not None:
        if renameat2(_AT_FDCWD, os.fsencode(source), _AT_FDCWD, os.fsencode(target), _RENAME_NOREPLACE) == 0:
            return
        code = ctypes.get_errno()
        if code == errno.EEXIST:
            raise FileExistsError(code, os.strerror(code), str(target))
        if code not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EPERM):
            raise OSError(code, os.strerror(code), str(target))
    if os.path.lexists(target):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(target))
    os.rename(source, target)


def exchange(a: Path, b: Path) -> bool:
    """Swap the paths `a` and `b` (both exist) in one atomic step: renameat2(RENAME_EXCHANGE), so
    a reader of either path sees one whole entry or the other, never none. False where the kernel,
    the file system or the C library cannot (the caller then falls back)."""
    renameat2 = _renameat2()
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _remove(path: Path) -> None:
    """Remove a folder, a file or a link, whichever `path` is."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def swap_into_place(staging: Path, path: Path) -> None:
    """Put the complete folder (or file) `staging` at `path`, replacing what is there only once the
    new one is whole; the old one is removed."""
    if not os.path.lexists(path):
        os.replace(staging, path)
    elif exchange(staging, path):
        # One step: at every instant `path` is the old entry or the new one; the old one now sits at
        # `staging` and goes with it.
        _remove(staging)
    else:  # no renameat2 here: two renames, with a moment between them without an entry at `path`
        retired = hidden_sibling(path, f"old-{uuid.uuid4().hex[:8]}")
        os.replace(path, retired)
        try:
            os.replace(staging, path)
        except BaseException:
            os.replace(retired, path)  # the old entry goes back: the user keeps what they had
            raise
        _remove(retired)


def rewrite_folder(path: str | Path, files: dict[str, bytes]) -> None:
    """Make the folder `path` hold `files` (name -> bytes) and nothing else: each file is written
    atomically inside it, then the files it held before and does not hold now are removed. The
    folder itself stays (it may be a mount point or a link), and its hidden entries are left alone."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        write_bytes_atomic(path / name, data)
    for entry in path.iterdir():
        if entry.name not in files and not entry.name.startswith(".") and entry.is_file():
            entry.unlink(missing_ok=True)


@contextlib.contextmanager
def exclusive_lock(lock_file: Path, what: str, target: str | None = None) -> Iterator[None]:
    """Hold an exclusive lock on `lock_file` for the block; a second holder gets an `InputError`
    (exit 2) at once rather than racing the first. The lock goes with the process, even on a kill."""
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_file, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(
                f"is being {what} by another evagate process; try again when it is done", file=target or str(lock_file)
            ) from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def refuse_existing(path: str | Path, overwrite: bool) -> None:
    """Nothing the user had is overwritten unless they ask: an existing `path` is bad input."""
    if Path(path).exists() and not overwrite:
        raise InputError("already exists (pass --overwrite to replace it)", file=str(path))


# The hidden folders a bundle or training-checkpoint write stages beside its target
# (`save_orbax_atomic`: `.NAME.tmp-XXXXXXXX`, `.NAME.old-XXXXXXXX`, and orbax's own staging suffix):
# what a killed write leaves.
_STAGING = re.compile(r"\..+\.(?:tmp|old)-[0-9a-f]{8}(?:\.orbax-checkpoint-tmp.*)?")


def is_staging_leftover(name: str) -> bool:
    return _STAGING.fullmatch(name) is not None


def remove_staging_leftovers(folder: Path, of: str | None = None) -> None:
    """Remove what killed writes staged in `folder`, or only those of the entry named `of` (call it
    only where no other writer of them works: under the folder's, or the entry's, lock)."""
    mine = None if of is None else f".{sibling_stem(of)}."
    if folder.is_dir():
        for entry in folder.iterdir():
            if is_staging_leftover(entry.name) and (mine is None or entry.name.startswith(mine)):
                _remove(entry)


def refuse_foreign_folder(out: Path, marker: str, own: frozenset[str], what: str) -> None:
    """`out`, a folder the command writes several files into, is new, empty, or one it wrote (it
    holds `marker`, or only the command's own entries, as a run killed early leaves it). A file,
    or a folder of other things, is bad input before any work."""
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError("is a file; give a folder", file=str(out), field="--out")
    if (out / marker).exists():
        return
    foreign = sorted(
        entry.name for entry in out.iterdir() if entry.name not in own and not is_staging_leftover(entry.name)
    )
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise InputError(
            f"holds files that are not {what} ({shown}); choose a new or empty folder", file=str(out), field="--out"
        )
