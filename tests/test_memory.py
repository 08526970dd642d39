"""``release_free_memory`` hands freed heap pages back to the OS (glibc)."""

import ctypes
import ctypes.util
import os

import pytest

from ctgym.memory import release_free_memory

_PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_freed_heap_pages_return_to_the_os():
    if not release_free_memory():
        pytest.skip("the C library has no malloc_trim (not glibc)")
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    # 64 MB in 16 kB blocks (under any mmap threshold: they come from the heap), touched so
    # they are resident; the last block stays live, so glibc cannot shrink the heap's top itself
    blocks = [libc.malloc(16384) for _ in range(4096)]
    for b in blocks:
        ctypes.memset(b, 1, 16384)
    for b in blocks[:-1]:
        libc.free(b)
    before = _rss_bytes()
    assert release_free_memory()
    released = before - _rss_bytes()
    libc.free(blocks[-1])
    assert released > 32 * 2**20, f"only {released / 2**20:.1f} MB of 64 MB freed went back to the OS"
