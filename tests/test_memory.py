"""Freed heap memory goes back to the operating system: what a training process holds after its
update is compiled (evagate.train.driver compiles first, then releases)."""

import ctypes
import ctypes.util
import sys

import pytest

from evagate.runtime.memory import _malloc_trim, release_freed_heap

BLOCK = 32 * 1024  # below glibc's mmap threshold: taken from the heap, not mapped on its own
BLOCKS = 4096  # 128 MB in all


def resident_mb() -> float:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or _malloc_trim() is None, reason="glibc's heap and Linux's /proc"
)
def test_the_free_pages_inside_a_fragmented_heap_are_returned():
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = [libc.malloc(BLOCK) for _ in range(BLOCKS)]
    for block in blocks:
        ctypes.memset(block, 1, BLOCK)  # resident
    # Every 64th block (and the last) stays in use, so the heap's top is never free and free()
    # alone returns nothing: only a trim hands back the free pages between the live blocks.
    kept = blocks[::64] + blocks[-1:]
    for i, block in enumerate(blocks):
        if i % 64 and i != BLOCKS - 1:
            libc.free(block)
    before = resident_mb()
    assert release_freed_heap()
    after = resident_mb()
    for block in kept:
        libc.free(block)
    assert before - after > 64, (before, after)
