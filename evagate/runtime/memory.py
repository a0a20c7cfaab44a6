"""Returning freed heap memory to the operating system.

Compiling a large XLA program allocates and frees most of a gigabyte of small blocks on the host;
glibc keeps freed blocks in its heap for reuse, so a training process would otherwise hold that
memory for its whole run and the first update's buffers would be allocated beside it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's malloc_trim, or None where the C library has none (macOS, musl)."""
    try:
        function = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_size_t]
    function.restype = ctypes.c_int
    return function


def release_freed_heap() -> bool:
    """Hand the heap's free pages back to the operating system (glibc's malloc_trim(0)). The blocks
    still in use are untouched. False where the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
