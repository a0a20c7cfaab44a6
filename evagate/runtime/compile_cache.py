"""JAX's persistent compilation cache, on by default for the CLI, so that a repeated `evagate
assess` loads its compiled kernels instead of compiling them again.

JAX documents the cache as trusted: whoever can write to it can make a JAX process run code. So
the default location is the user's own cache folder, created private (0700), and a folder that is
not wholly the user's (it, or anything in it, belongs to another user, is writable by others or is
a link; or a folder above it lets another user rename it) is refused: the command runs without a
cache and says so. No JAX import here: the CLI decides before JAX starts, and `configure` touches `jax.config` only when asked.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

CACHE_ENV = "EVAGATE_CACHE_DIR"


@dataclass(frozen=True)
class CacheChoice:
    directory: Path | None  # None: no persistent cache
    note: str = ""  # why not, when a cache was wanted but refused


def default_cache_dir() -> Path:
    """$EVAGATE_CACHE_DIR, else $XDG_CACHE_HOME/evagate/jax, else ~/.cache/evagate/jax."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "evagate" / "jax"


def choose_cache(directory: Path | None, enabled: bool = True) -> CacheChoice:
    """Create (private) or check the cache folder. Refuses one that group or others may write to."""
    if not enabled:
        return CacheChoice(None)
    directory = (directory or default_cache_dir()).expanduser()
    try:
        # Each missing level is made private: `mkdir(parents=True)` would give the folders above the
        # umask's permissions, which the check of the folders above may then refuse.
        for level in [*reversed(directory.absolute().parents), directory.absolute()]:
            if not level.exists():
                level.mkdir(mode=0o700)
        mode = directory.stat().st_mode
    except OSError as exc:
        return CacheChoice(None, f"compilation cache disabled: cannot use {directory} ({exc.strerror})")
    if mode & (stat.S_IWGRP | stat.S_IWOTH):
        return CacheChoice(
            None,
            f"compilation cache disabled: {directory} is writable by other users, and JAX runs what its cache holds",
        )
    problem = _untrusted_entry(directory) or _untrusted_ancestor(directory)
    if problem:
        return CacheChoice(None, f"compilation cache disabled: {problem}, and JAX runs what its cache holds")
    return CacheChoice(directory)


MAX_CHECKED_ENTRIES = 100_000  # a cache larger than this is not walked entry by entry: refused


def _untrusted_entry(directory: Path) -> str:
    """Why the cache folder cannot be trusted, or "": the folder and everything in it must belong
    to this user, be writable by nobody else, and hold no links (a link could point anywhere)."""
    me = os.getuid()
    count = 0
    for folder, dirs, files in os.walk(directory, followlinks=False):
        for name in ("", *dirs, *files):
            path = os.path.join(folder, name) if name else folder
            count += 1
            if count > MAX_CHECKED_ENTRIES:
                return f"{directory} holds more than {MAX_CHECKED_ENTRIES:,} entries"
            info = os.lstat(path)
            if stat.S_ISLNK(info.st_mode):
                return f"{path} is a symbolic link"
            if info.st_uid != me:
                return f"{path} belongs to another user"
            if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
                return f"{path} is writable by other users"
    return ""


def _untrusted_ancestor(directory: Path) -> str:
    """Why a folder above the cache lets another user swap the cache for their own, or "": each must
    belong to this user or to root, and be writable by no one outside its group unless it is
    sticky (as /tmp is, where only an entry's owner may rename it). Its group may write: under
    the usual private user groups (umask 002) a user's own folders are group-writable."""
    me = os.getuid()
    for folder in directory.resolve().parents:
        info = os.stat(folder)
        if info.st_uid not in (me, 0):
            return f"{folder}, a folder above {directory}, belongs to another user"
        if info.st_mode & stat.S_IWOTH and not info.st_mode & stat.S_ISVTX:
            return f"{folder}, a folder above {directory}, is writable by every user"
    return ""


JAX_SETTINGS = {
    # Every kernel is cached: the assessment's are small, and compiling them is most of a gate's time.
    "jax_persistent_cache_min_compile_time_secs": "0",
    "jax_persistent_cache_min_entry_size_bytes": "0",
}


def configure(choice: CacheChoice) -> None:
    """Point JAX at the chosen folder before its first compilation. Before JAX is imported this
    only sets its environment variables, so a command that never imports JAX does not start it."""
    import sys

    if choice.directory is None:
        return
    from evagate.runtime.exported import EXPORT_ENV

    # Exported kernels (evagate.runtime.exported) live beside XLA's cache and are on exactly when it is.
    os.environ[EXPORT_ENV] = str(choice.directory / "exported")
    settings = {"jax_compilation_cache_dir": str(choice.directory), **JAX_SETTINGS}
    if "jax" in sys.modules:
        import jax

        for name, value in settings.items():
            jax.config.update(name, value if name.endswith("_dir") else float(value) if "secs" in name else int(value))
    else:
        os.environ.update({name.upper(): value for name, value in settings.items()})
